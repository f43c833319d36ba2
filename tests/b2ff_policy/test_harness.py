"""Evaluation harness on the fake env: shared-prefix branching reproduces independent episodes, the
candidate oracle and its labels, candidate-branch reuse, bad policies, the selector context."""

from __future__ import annotations

import numpy as np
import pytest
from fake_policies import DeterministicFake, FakeInjectEnv, ReturnsNaN, fake_instance

from b2ff_policy.harness import EvalConfig, run_instance
from b2ff_policy.rules import deployable_rules

ORACLE = "oracle"
# the fixed rules (b2ff: test_selector.py, b2ff-abstain: test_selector_floor.py)
ONLINE = tuple(r for r in deployable_rules() if r not in ("b2ff", "b2ff-abstain"))
ALL = (ORACLE, *ONLINE)  # the oracle first: the rules after it reuse its candidate branches
SAME = ("success", "sim_steps", "f", "chosen_offset", "chosen_index", "modes", "injected", "error")


def _env():
    return FakeInjectEnv(horizon=100, goal=0.8)


def test_branched_rows_equal_independent_episodes():
    cfg = EvalConfig(rules=ONLINE, seed=3)
    branched = run_instance(_env(), DeterministicFake(), fake_instance(), cfg)
    alone = run_instance(
        _env(), DeterministicFake(), fake_instance(), EvalConfig(rules=ONLINE, seed=3, branching="off")
    )
    assert [r["rule"] for r in branched] == [r["rule"] for r in alone] == list(ONLINE)
    for a, b in zip(branched, alone, strict=True):
        assert {k: a[k] for k in SAME} == {k: b[k] for k in SAME}, a["rule"]
        assert a["branched"] and not b["branched"]
    assert len({r["success"] for r in branched}) == 2  # the case discriminates between rules


def test_oracle_labels_and_candidate_branch_reuse():
    rows = {r["rule"]: r for r in run_instance(_env(), DeterministicFake(), fake_instance(), EvalConfig(rules=ALL))}
    o = rows[ORACLE]
    assert o["candidate_indices"] == [2, 3, 4, 5, 7]  # f = 3, Delta = (-1, 0, 1, 2, 4)
    assert len(o["labels"]) == 5 and o["success"] == any(o["labels"]) and 0 < sum(o["labels"]) < 5
    for name, pos in (("fixed-previous", 0), ("fixed-current", 1), ("fixed-near", 2)):
        assert rows[name]["success"] == o["labels"][pos] and rows[name]["chosen_offset"] == pos - 1
    for name in ("fixed-previous", "fixed-current", "fixed-near", "random", "visual-nearest"):
        assert rows[name]["reused"] and rows[name]["new_sim_steps"] == 0  # the oracle ran their candidate
        assert rows[name]["success"] == o["labels"][o["candidate_indices"].index(rows[name]["chosen_index"])]
    assert not rows["replan"]["reused"] and not rows["jittered-nominal"]["reused"]
    # sim steps actually executed vs what independent episodes would have cost
    executed = sum(r["new_sim_steps"] for r in rows.values())
    independent = sum(r["sim_steps"] for n, r in rows.items() if n != ORACLE) + sum(o["candidate_sim_steps"])
    assert o["new_sim_steps"] > o["prefix_sim_steps"] > 0  # the prefix is counted once, on the first row
    assert executed < 0.7 * independent


def test_episode_ending_before_the_trigger_gives_every_rule_that_episode():
    env = FakeInjectEnv(horizon=100, goal=0.8, inject_step=95)  # success comes first
    rows = run_instance(env, DeterministicFake(), fake_instance(), EvalConfig(rules=("no-fix", "fixed-near", ORACLE)))
    assert all(r["success"] and not r["injected"] and r["f"] is None for r in rows)
    assert [r["reused"] for r in rows] == [False, True, True] and rows[2]["labels"] == []


def test_a_bad_policy_fails_its_rows_and_the_run_goes_on():
    class Bad(ReturnsNaN):
        deterministic = True

    rows = run_instance(_env(), Bad(noise=0.0), fake_instance(), EvalConfig(rules=("no-fix", "fixed-near", ORACLE)))
    assert all(not r["success"] and "invalid chunk" in r["error"] for r in rows)


def test_oracle_context_holds_the_selector_sample():
    rows = run_instance(_env(), DeterministicFake(), fake_instance(), EvalConfig(rules=(ORACLE,)), want_context=True)
    ctx = rows[0]["_context"]
    assert ctx["labels"].tolist() == rows[0]["labels"]
    assert ctx["candidate_encodings"].shape == (5, 4) and ctx["candidate_payloads"].shape == (5, 4)
    assert ctx["history/state"].shape == (4, 16)  # H_f: the last 4 decision-point observations, o_f last
    np.testing.assert_array_equal(ctx["obs/state"], ctx["history/state"][-1])
    assert ctx["candidate_offsets"].tolist() == [-1, 0, 1, 2, 4]


def test_unknown_rule_and_branching_fail_before_running():
    with pytest.raises(ValueError, match="did you mean .fixed-current"):
        run_instance(_env(), DeterministicFake(), fake_instance(), EvalConfig(rules=("fixed-currnet",)))
    with pytest.raises(ValueError, match="branching"):
        run_instance(_env(), DeterministicFake(), fake_instance(), EvalConfig(rules=("no-fix",), branching="sometimes"))


def test_the_oracle_is_a_registered_rule_that_only_the_harness_runs():
    from b2ff_policy.harness import run_recovery_episode
    from b2ff_policy.recovery import RecoveryWrapper
    from b2ff_policy.rules import is_deployable, make_rule
    from b2ff_policy.triggers import make_trigger

    oracle = make_rule(ORACLE)
    assert oracle.needs_snapshot and not is_deployable(ORACLE) and ORACLE not in ONLINE
    assert oracle.outcome([False, True, True]) == (True, 1) and oracle.outcome([False, False]) == (False, 0)
    w = RecoveryWrapper(DeterministicFake(), oracle, make_trigger("controlled"))
    with pytest.raises(RuntimeError, match="cannot select online"):
        run_recovery_episode(_env(), w, fake_instance())


class _TwoPhysicsEnv(FakeInjectEnv):
    """The fake env with a physics switch that says in ``info`` which physics ran (as B2FFLiberoEnv)."""

    def __init__(self, **kw):
        super().__init__(**kw)
        self.physics, self.switches = "exact", []

    def set_physics(self, physics):
        self.physics = physics
        self.switches.append((getattr(self, "t", None), physics))

    def _info(self):
        return {**super()._info(), "physics": self.physics}


def test_physics_from_trigger_runs_the_prefix_exact_and_every_branch_split():
    env = _TwoPhysicsEnv(horizon=100, goal=0.8)
    cfg = EvalConfig(rules=("no-fix", "fixed-near", ORACLE), physics="split", physics_from="trigger", draws=2)
    rows = run_instance(env, DeterministicFake(), fake_instance(), cfg)
    assert {r["physics"] for r in rows} == {"split"}
    # one prefix for both draws: exact before the reset, split from the recovery entry (3 chunks of 5)
    assert env.switches == [(None, "exact"), (15, "split")]
    plain = EvalConfig(rules=cfg.rules, draws=2)
    exact = run_instance(FakeInjectEnv(horizon=100, goal=0.8), DeterministicFake(), fake_instance(), plain)
    assert [r["success"] for r in rows] == [r["success"] for r in exact]  # the fake's physics is one physics
    ended = _TwoPhysicsEnv(horizon=100, goal=0.8, inject_step=95)  # success before the trigger: never split
    assert {r["physics"] for r in run_instance(ended, DeterministicFake(), fake_instance(), cfg)} == {"exact"}


def test_physics_options_are_checked_before_running():
    with pytest.raises(ValueError, match="physics 'fast' is not one of exact, split"):
        EvalConfig(physics="fast").validate()
    with pytest.raises(ValueError, match="physics_from 'reset' is not one of start, trigger"):
        EvalConfig(physics_from="reset").validate()
    with pytest.raises(ValueError, match="needs branching"):
        EvalConfig(physics="split", physics_from="trigger", branching="off").validate()
    with pytest.raises(TypeError, match="has no set_physics"):
        cfg = EvalConfig(rules=("no-fix",), physics="split", physics_from="trigger")
        run_instance(FakeInjectEnv(), DeterministicFake(), fake_instance(), cfg)


TIMING = ("seconds", "policy_seconds", "bank_seconds", "select_seconds", "new_sim_steps")


def _outcomes(rows):
    return [{k: v for k, v in r.items() if k not in (*TIMING, "entry_cached", "_context")} for r in rows]


@pytest.mark.parametrize("draw_from", ["trigger", "start"])
def test_entry_cache_gives_the_same_rows_bit_for_bit(tmp_path, draw_from):
    rules = ("no-fix", "fixed-near", "random", ORACLE)
    plain = EvalConfig(rules=rules, draws=3, draw_sigma=0.05, draw_from=draw_from, seed=1)
    cached = EvalConfig(**{**plain.__dict__, "entry_cache": str(tmp_path)})
    want = run_instance(_env(), DeterministicFake(), fake_instance(), plain, want_context=True)
    first = run_instance(_env(), DeterministicFake(), fake_instance(), cached, want_context=True)
    assert len(list(tmp_path.glob("*.json"))) == len(list(tmp_path.glob("*.npz")))  # a manifest per entry
    assert len(list(tmp_path.glob("*.npz"))) == (1 if draw_from == "trigger" else 3)  # one prefix per own noise
    again = run_instance(_env(), DeterministicFake(), fake_instance(), cached, want_context=True)
    for rows in (first, again):
        assert _outcomes(rows) == _outcomes(want)
        for a, b in zip(rows, want, strict=True):
            if "_context" in b:
                for k in b["_context"]:
                    assert np.asarray(a["_context"][k]).tobytes() == np.asarray(b["_context"][k]).tobytes(), k
    assert not any(r.get("entry_cached") for r in first) and all(r["entry_cached"] for r in again)
    assert sum(r["new_sim_steps"] for r in again) < sum(r["new_sim_steps"] for r in want)  # no prefix ran
    # another protocol is another key: nothing is reused across it
    other = EvalConfig(**{**cached.__dict__, "seed": 2})
    assert not any(r.get("entry_cached") for r in run_instance(_env(), DeterministicFake(), fake_instance(), other))
