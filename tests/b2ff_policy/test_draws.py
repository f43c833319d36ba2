"""Noise draws on the fake env: draw 0 is the run without draws, draws differ only after the recovery
entry, a draw repeats bit for bit branched or not, a branch is never reused across draws, draws from the
start move the context, and a policy not declared deterministic draws its seeds."""

from __future__ import annotations

import numpy as np
import pytest
from fake_policies import DeterministicFake, FakeForesightPolicy, FakeInjectEnv, fake_instance

from b2ff_policy.draws import ActionNoise, draw_seed
from b2ff_policy.harness import EvalConfig, run_instance, run_recovery_episode
from b2ff_policy.recovery import RecoveryWrapper
from b2ff_policy.rules import make_rule
from b2ff_policy.triggers import make_trigger

SAME = ("success", "sim_steps", "f", "chosen_offset", "chosen_index", "modes", "injected", "error", "labels")
RULES = ("oracle", "no-fix", "fixed-previous", "fixed-current", "fixed-near", "replan")
SIGMA = 0.3  # large, so that on the smooth fake env the draws end at other steps


class RecordingEnv(FakeInjectEnv):
    """Logs every executed action with its episode step, across resets and restores."""

    def __init__(self, **kw) -> None:
        super().__init__(horizon=100, goal=0.8, **kw)
        self.log: list[tuple[int, tuple[float, ...]]] = []

    def step(self, chunk):
        for i, a in enumerate(np.atleast_2d(chunk)):
            self.log.append((self.t + i, tuple(np.asarray(a, np.float64))))
        return super().step(chunk)


def _outcome(rows: list[dict]) -> list[dict]:
    return [{k: r.get(k) for k in ("rule", "draw", *SAME)} for r in rows]


def _cfg(**kw) -> EvalConfig:
    return EvalConfig(**{"rules": RULES, "draw_sigma": SIGMA, **kw})


def test_draw_zero_is_the_run_without_draws():
    one = run_instance(RecordingEnv(), DeterministicFake(), fake_instance(), _cfg())
    many = run_instance(RecordingEnv(), DeterministicFake(), fake_instance(), _cfg(draws=3))
    assert [r["draw"] for r in one] == [0] * len(RULES)
    assert _outcome(one) == _outcome([r for r in many if r["draw"] == 0])
    # and the episode loop without any draw machinery (draw=None) gives draw 0's no-fix row
    w = RecoveryWrapper(DeterministicFake(), make_rule("no-fix"), make_trigger("controlled"))
    alone = run_recovery_episode(RecordingEnv(), w, fake_instance())
    nofix = next(r for r in one if r["rule"] == "no-fix")
    assert {k: alone[k] for k in SAME if k != "labels"} == {k: nofix[k] for k in SAME if k != "labels"}


def test_two_draws_agree_before_the_recovery_entry_and_differ_after():
    logs = []  # per draw: episode step -> executed action of its no-fix episode
    for d in (0, 1, 2):
        env = RecordingEnv()
        cfg = EvalConfig(rules=("no-fix",), draw_sigma=SIGMA, draws=3, branching="off")
        run_instance(env, DeterministicFake(), fake_instance(), cfg, draws=(d,))
        logs.append(dict(env.log))
    entry = 15  # FakeInjectEnv: injected at step 12 within chunk 3 (L = 5): the first noisy step is 15
    for d in (1, 2):
        before = [s for s in logs[0] if s < entry]
        assert all(logs[d][s] == logs[0][s] for s in before)
        after = [s for s in logs[0] if s >= entry and s in logs[d]]
        assert after and all(logs[d][s] != logs[0][s] for s in after)
    assert logs[1][entry] != logs[2][entry]  # draws differ from each other


def test_noise_is_a_pure_function_of_seed_instance_draw_and_step():
    a, b = ActionNoise(0, "x", 1, 1e-3), ActionNoise(0, "x", 1, 1e-3)
    np.testing.assert_array_equal(a.eps(40), b.eps(40))
    for other in (ActionNoise(1, "x", 1, 1e-3), ActionNoise(0, "y", 1, 1e-3), ActionNoise(0, "x", 2, 1e-3)):
        assert not np.array_equal(a.eps(40), other.eps(40))
    assert not np.array_equal(a.eps(40), a.eps(41))
    chunk = np.full((3, 7), 0.9999, np.float32)
    out = a(chunk, {"recovery_entry": 2, "episode_sim_steps": 40})
    assert out.shape == (3, 7) and np.all(np.abs(out) <= 1.0)  # clipped to the action box
    np.testing.assert_array_equal(ActionNoise(0, "x", 0, 1e-3)(chunk, {"recovery_entry": 2}), chunk)  # draw 0
    np.testing.assert_array_equal(a(chunk, {"episode_sim_steps": 5}), chunk)  # before the trigger's point
    with pytest.raises(ValueError, match="draw_from"):
        ActionNoise(0, "x", 1, 1e-3, start="middle")


def test_a_draw_repeats_bitwise_branched_or_not_and_no_branch_crosses_draws():
    branched = run_instance(RecordingEnv(), DeterministicFake(), fake_instance(), _cfg(draws=3))
    again = run_instance(RecordingEnv(), DeterministicFake(), fake_instance(), _cfg(draws=3))
    alone = run_instance(RecordingEnv(), DeterministicFake(), fake_instance(), _cfg(draws=3, branching="off"))
    assert _outcome(branched) == _outcome(again)
    key = lambda r: (r["draw"], r["rule"])  # noqa: E731
    un = {key(r): r for r in alone}
    for r in branched:
        if r["rule"] != "oracle":  # the oracle runs branched in any case
            assert {k: r.get(k) for k in SAME} == {k: un[key(r)].get(k) for k in SAME}, key(r)
    by = {key(r): r for r in branched}
    # the case discriminates: fixed-previous fails in draw 0 and succeeds in the others, so a branch
    # reused across draws would show
    assert [by[(d, "fixed-previous")]["success"] for d in range(3)] == [False, True, True]
    for d in range(3):
        o = by[(d, "oracle")]
        for name, pos in (("fixed-previous", 0), ("fixed-current", 1), ("fixed-near", 2)):
            row = by[(d, name)]
            assert row["reused"] and row["success"] == o["labels"][pos]  # reused within its own draw
            assert row["sim_steps"] == o["candidate_sim_steps"][pos]
    # one prefix for every draw: its steps counted once, on draw 0's first row
    firsts = [r for r in branched if r["rule"] == "oracle"]
    assert firsts[0]["new_sim_steps"] == sum(firsts[0]["candidate_sim_steps"]) - 4 * firsts[0]["prefix_sim_steps"]
    assert all(r["new_sim_steps"] == sum(r["candidate_sim_steps"]) - 5 * r["prefix_sim_steps"] for r in firsts[1:])


def test_draws_from_the_start_move_the_context_and_run_their_own_prefix():
    cfg = _cfg(draws=3, draw_from="start", rules=("oracle", "no-fix"))
    rows = run_instance(RecordingEnv(), DeterministicFake(), fake_instance(), cfg, want_context=True)
    oracles = [r for r in rows if r["rule"] == "oracle"]
    obs = [r["_context"]["obs/state"] for r in oracles]
    assert not np.array_equal(obs[0], obs[1]) and not np.array_equal(obs[1], obs[2])  # o_f moved
    # every draw ran its own prefix (counted on its first row) and then its five candidates
    assert all(r["new_sim_steps"] == sum(r["candidate_sim_steps"]) - 4 * r["prefix_sim_steps"] for r in oracles)
    trig = run_instance(RecordingEnv(), DeterministicFake(), fake_instance(), _cfg(draws=2), want_context=True)
    ctx = [r["_context"] for r in trig if r["rule"] == "oracle"]
    np.testing.assert_array_equal(ctx[0]["obs/state"], ctx[1]["obs/state"])  # from the trigger: one context


def test_a_policy_not_declared_deterministic_draws_its_seeds():
    seeds = []

    class Seeds(FakeForesightPolicy):
        def reset(self, instruction, *, seed=None):
            seeds.append(seed)
            super().reset(instruction, seed=seed)

    env = RecordingEnv()
    rows = run_instance(env, Seeds(noise=0.05), fake_instance(), EvalConfig(rules=("no-fix",), draws=3, seed=4))
    assert [r["draw"] for r in rows] == [0, 1, 2] and not any(r["branched"] for r in rows)
    assert seeds == [4, draw_seed(4, 1), draw_seed(4, 2)] and len(set(seeds)) == 3
    assert draw_seed(4, 0) == 4


def test_bad_draw_settings_fail_before_running():
    for kw, match in (({"draws": 0}, "draws"), ({"draw_sigma": -1.0}, "draw_sigma"), ({"draw_from": "x"}, "draw_from")):
        with pytest.raises(ValueError, match=match):
            EvalConfig(**kw).validate()


@pytest.mark.slow
@pytest.mark.ci_slow
def test_real_labels_over_draws_resume_and_keep_draw_zero(tmp_path):
    """On the real env: a K = 2 label run resumed from a K = 1 run runs draw 1 only and completes the
    sample; draw 0 of a fresh K = 2 run is bitwise the K = 1 run's."""
    import json

    from b2ff_policy.leaderboard import LeaderboardConfig, run_leaderboard
    from b2ff_policy.oracle_data import load_oracle_dataset

    def board(out, k):
        rules = ("no-fix", "oracle")
        return LeaderboardConfig(
            suites=("Object",),
            split="train",
            n=1,
            eval=EvalConfig(rules=rules, draws=k),
            workers=1,
            qualitative=0,
            oracle_draws=True,
            out=out,
        )

    def rows(out):
        return [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]

    run_leaderboard(board(tmp_path / "a", 1))
    one = rows(tmp_path / "a")
    sm = run_leaderboard(board(tmp_path / "a", 2))  # resume: draw 1 only
    both = rows(tmp_path / "a")
    assert sm["ran_instances"] == 1 and both[: len(one)] == one and [r["draw"] for r in both[len(one) :]] == [1, 1]
    assert all(r["draw_noise"] == "N(0,0.001^2) from trigger" and r["machine"]["simd"] for r in both[len(one) :])
    (sample,) = load_oracle_dataset(tmp_path / "a" / "oracle_Object_train.hdf5")
    oracle = {r["draw"]: r for r in both if r["rule"] == "oracle"}
    assert sample["draw_labels"].tolist() == [oracle[0]["labels"], oracle[1]["labels"]]
    assert sample["labels"].tolist() == oracle[0]["labels"] and sample["no_fix_draws"].shape == (2,)
    run_leaderboard(board(tmp_path / "b", 2))
    keep = ("instance", "rule", "draw", "success", "sim_steps", "f", "labels", "candidate_sim_steps", "modes")
    fresh = {(r["rule"], r["draw"]): {k: r.get(k) for k in keep} for r in rows(tmp_path / "b")}
    assert {(r["rule"], r["draw"]): {k: r.get(k) for k in keep} for r in both} == fresh
