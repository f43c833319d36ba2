"""RecoveryWrapper (Algorithm 1), the familiar-future bank and the selection rules, on fakes (ms)."""

from __future__ import annotations

import numpy as np
import pytest
from fake_policies import FakeForesightPolicy, fake_obs

from b2ff_policy.bank import BankConfig, FamiliarFutureBank
from b2ff_policy.protocol import Milestone
from b2ff_policy.recovery import RecoveryConfig, RecoveryWrapper
from b2ff_policy.rules import RULES, RecoveryContext, deployable_rules, make_rule
from b2ff_policy.triggers import ControlledTrigger, DelayedTrigger, make_trigger


class Spy(FakeForesightPolicy):
    """Records every protocol call: ("predict",) / ("act", payload[0]) / ("imagine",)."""

    def __init__(self):
        super().__init__(noise=0.0)
        self.calls = []

        self.inside = False  # predict's own inner calls are not protocol calls

    def predict(self, obs):
        self.calls.append(("predict",))
        self.inside = True
        try:
            return super().predict(obs)
        finally:
            self.inside = False

    def act(self, obs, milestone):
        if not self.inside:
            self.calls.append(("act", round(float(milestone.payload[0]), 6)))
        return super().act(obs, milestone)

    def imagine(self, milestone):
        if not self.inside:
            self.calls.append(("imagine",))
        return super().imagine(milestone)


def test_bank_build_tail_extension_and_dropped_indices():
    p = FakeForesightPolicy(noise=0.0)
    p.reset("x", seed=0)
    bank = FamiliarFutureBank.build(p, fake_obs(0), 12)
    assert len(bank) == 12 and [bank[m].index for m in range(1, 13)] == list(range(1, 13))
    np.testing.assert_allclose(bank[3].payload, bank.origin.payload + 3 * p.step, atol=1e-6)
    c = bank.candidates(11, (-1, 0, 1, 2, 4))  # needs index 15: extended from the last milestone
    assert [x.index for x in c] == [10, 11, 12, 13, 15] and len(bank) == 15 and bank.extended == 3
    np.testing.assert_allclose(bank[15].payload, bank.origin.payload + 15 * p.step, atol=1e-5)
    c = bank.candidates(1, (-1, 0, 1, 2, 4))  # index 0 is dropped, never extended backward
    assert [x.offset for x in c] == [0, 1, 2, 4]
    with pytest.raises(IndexError):
        bank[0]


def test_bank_spacing_places_candidates_s_milestones_apart_and_keeps_their_offsets():
    p = FakeForesightPolicy(noise=0.0)
    p.reset("x", seed=0)
    bank = FamiliarFutureBank.build(p, fake_obs(0), 12)
    c = bank.candidates(5, (-1, 0, 1, 2, 4), spacing=3)  # indices 2, 5, 8, 11, 17: the last one extended
    assert [x.offset for x in c] == [-1, 0, 1, 2, 4] and [x.index for x in c] == [2, 5, 8, 11, 17]
    np.testing.assert_allclose(c[-1].milestone.payload, bank.origin.payload + 17 * p.step, atol=1e-5)
    assert [x.index for x in bank.candidates(2, (-1, 0, 1), spacing=3)] == [2, 5]  # 2 - 3 < 1: dropped
    with pytest.raises(ValueError, match="spacing"):
        bank.candidates(5, (0,), spacing=0)
    with pytest.raises(ValueError, match="spacing"):
        RecoveryConfig(bank=BankConfig(spacing=0)).validate()


class FakeEnvInfo:
    """Decision-point infos of an episode whose failure is injected inside chunk ``inject_chunk``."""

    def __init__(self, inject_chunk: int, L: int = 5):
        self.inject_chunk, self.L = inject_chunk, L

    def info(self, t: int) -> dict:  # before decision chunk t (t-1 chunks executed)
        done = (t - 1) * self.L
        s = (self.inject_chunk - 1) * self.L + 2
        if done < s:
            return {"episode_sim_steps": done, "failure": {"injected": False}}
        return {
            "episode_sim_steps": done,
            "recovery_entry": self.inject_chunk,
            "failure": {"injected": True, "sim_step": s},
        }


def _run(wrapper, env, chunks=12):
    wrapper.reset("task", seed=0)
    for t in range(1, chunks + 1):
        wrapper.step(fake_obs(t), env.info(t))


def test_algorithm1_call_sequence_and_window():
    p = Spy()
    w = RecoveryWrapper(p, make_rule("fixed-current"), ControlledTrigger(), RecoveryConfig(window=5))
    _run(w, FakeEnvInfo(inject_chunk=3))
    assert p.calls[:12] == [("imagine",)] * 12  # BuildBank before the first action
    rest = [c for c in p.calls[12:] if c[0] != "imagine"]
    # chunks 1-3 joint (the failure lands inside chunk 3), 4-8 action-only with v* = bank[f=3], then joint
    assert w.record.modes == ["joint"] * 3 + ["action-only"] * 5 + ["joint"] * 4
    v3 = round(float(w.record.bank[3].payload[0]), 6)
    assert rest == [("predict",)] * 3 + [("act", v3)] * 5 + [("predict",)] * 4
    rec = w.record.recoveries[0]
    assert (rec["f"], rec["t"], rec["offset"], rec["candidate_indices"]) == (3, 4, 0, [2, 3, 4, 5, 7])
    assert len(w.record.recoveries) == 1  # no re-trigger after the window (the paper's protocol)


def test_retrigger_option_allows_a_new_window_on_a_new_index():
    class TwoFailures:
        name = "two"

        def reset(self):
            pass

        def index(self, t, obs, info):
            return 2 if 3 <= t < 9 else (9 if t >= 9 else None)

    w = RecoveryWrapper(FakeForesightPolicy(), make_rule("fixed-near"), TwoFailures(), RecoveryConfig(retrigger=True))
    _run(w, FakeEnvInfo(99), chunks=16)
    assert [r["f"] for r in w.record.recoveries] == [2, 9]
    assert w.record.modes == ["joint"] * 2 + ["action-only"] * 5 + ["joint"] + ["action-only"] * 5 + ["joint"] * 3


def test_no_fix_stays_nominal_and_replan_holds_one_prediction():
    w = RecoveryWrapper(FakeForesightPolicy(), make_rule("no-fix"), ControlledTrigger())
    _run(w, FakeEnvInfo(2))
    assert set(w.record.modes) == {"joint"} and w.record.recoveries[0]["recovering"] is False
    p = Spy()
    w = RecoveryWrapper(p, make_rule("replan"), ControlledTrigger())
    _run(w, FakeEnvInfo(2))
    acts = [c for c in p.calls if c[0] == "act"]
    assert len(acts) == 5 and len(set(acts)) == 1  # one future from o_f, held
    assert w.record.recoveries[0]["candidate_indices"] == []  # does not use the bank


def _ctx(f=5, obs=None, seed=0):
    p = FakeForesightPolicy(noise=0.0)
    p.reset("x", seed=0)
    bank = FamiliarFutureBank.build(p, fake_obs(0), 12)
    return RecoveryContext(
        p, f, obs or fake_obs(1), [], bank.candidates(f, (-1, 0, 1, 2, 4)), np.random.default_rng(seed)
    )


def test_fixed_rules_pick_their_offsets_with_nearest_fallback():
    ctx = _ctx()
    for name, want in (("fixed-previous", -1), ("fixed-current", 0), ("fixed-near", 1)):
        sel = make_rule(name).select(ctx)
        assert ctx.candidates[sel.candidate].offset == want
    edge = _ctx(f=1)  # offset -1 would be index 0: the nearest valid offset (0) is used
    assert edge.candidates[make_rule("fixed-previous").select(edge).candidate].offset == 0


def test_visual_nearest_and_random():
    ctx = _ctx()
    target = ctx.candidates[3].milestone.payload  # make o_f look like candidate 3
    s = np.zeros(16, np.float32)
    s[:4] = target
    ctx.obs = {"state": s}
    sel = make_rule("visual-nearest").select(ctx)
    assert sel.candidate == 3 and len(sel.scores) == 5
    picks = [make_rule("random").select(_ctx(seed=s)).candidate for s in range(20)]
    assert picks == [make_rule("random").select(_ctx(seed=s)).candidate for s in range(20)]  # seeded
    assert len(set(picks)) > 2


def test_jittered_nominal_varies_per_chunk_and_is_seeded():
    def window(seed):
        p = Spy()
        w = RecoveryWrapper(p, make_rule("jittered-nominal", sigma=0.5), ControlledTrigger())
        w.reset("t", seed=seed)
        env = FakeEnvInfo(2)
        for t in range(1, 10):
            w.step(fake_obs(t), env.info(t))
        return [c for c in p.calls if c[0] == "act"]

    a = window(0)
    assert len(a) == 5 and len(set(a)) == 5  # a fresh perturbed subgoal every recovery chunk
    assert a == window(0) and a != window(1)


def test_delayed_trigger_fires_k_steps_late():
    env = FakeEnvInfo(inject_chunk=3, L=5)  # injected at sim step 12
    trig = DelayedTrigger(delay_steps=8)  # -> step 20, the decision point before chunk 5
    fired = [t for t in range(1, 10) if trig.index(t, None, env.info(t)) is not None]
    assert fired[0] == 5 and trig.index(5, None, env.info(5)) == 4
    assert DelayedTrigger(0).index(4, None, env.info(4)) == ControlledTrigger().index(4, None, env.info(4)) == 3


def test_registries_name_the_closest():
    with pytest.raises(ValueError, match="did you mean 'fixed-near'"):
        make_rule("fixed-nearr")
    with pytest.raises(ValueError, match="did you mean 'online'.*known: controlled, delayed, online"):
        make_trigger("onlin")
    with pytest.raises(RuntimeError, match="'b2ff' is not bound"):  # the learned selector needs its binding
        make_rule("b2ff").select(None)
    for name in RULES:
        assert make_rule(name).name == name
    assert deployable_rules() == tuple(n for n in RULES if n != "oracle")
    assert make_rule("oracle").needs_snapshot


def test_bank_config_defaults_are_the_papers():
    assert BankConfig() == BankConfig(size=12, offsets=(-1, 0, 1, 2, 4))
    assert RecoveryConfig().window == 5 and RecoveryConfig().history == 4
    assert isinstance(Milestone(np.zeros(3, np.float32)).nbytes, int)


def test_episode_runner_records_and_survives_a_bad_policy():
    from fake_policies import FakeInjectEnv, ReturnsNaN

    from b2ff_policy.harness import run_recovery_episode

    inst = {
        "id": "x-1",
        "suite": "Object",
        "task_id": 0,
        "init_state_id": 0,
        "failure": {"type": "gripper_xy", "bin": 0},
    }
    w = RecoveryWrapper(FakeForesightPolicy(noise=0.0), make_rule("fixed-near"), ControlledTrigger())
    rec = run_recovery_episode(FakeInjectEnv(), w, inst)
    assert rec["injected"] and rec["f"] == 3 and rec["chosen_offset"] == 1 and rec["error"] is None
    assert rec["modes"].startswith("jjjaaaaa")
    bad = RecoveryWrapper(ReturnsNaN(), make_rule("fixed-current"), ControlledTrigger())
    rec = run_recovery_episode(FakeInjectEnv(), bad, inst)
    assert rec["success"] is False and "invalid chunk" in rec["error"]


@pytest.mark.parametrize("release", ["window", "reached"])
def test_release_when_reached_ends_the_hold_at_the_first_reached_decision_point(release):
    """release="reached" (issue 39): the hold ends at the first decision point (after one held chunk) whose
    encoding is within the policy's own one-chunk step at o_f of v*; "window" holds all W chunks."""
    p = FakeForesightPolicy(noise=0.0)
    cfg = RecoveryConfig(window=5, release=release)
    w = RecoveryWrapper(p, make_rule("fixed-current"), ControlledTrigger(), cfg)
    env = FakeEnvInfo(inject_chunk=3)
    w.reset("task", seed=0)
    for t in range(1, 13):
        obs = fake_obs(t)
        if t == 6:  # the second held chunk's decision point: the state is the held milestone's
            obs = {"state": np.concatenate([w.selection.milestone.payload, np.zeros(12, np.float32)])}
        w.step(obs, env.info(t))
    rec = w.record.recoveries[0]
    if release == "window":
        assert w.record.modes == ["joint"] * 3 + ["action-only"] * 5 + ["joint"] * 4
        assert "released" not in rec
    else:
        assert w.record.modes == ["joint"] * 3 + ["action-only"] * 2 + ["joint"] * 7
        assert rec["released"] == 2
        assert rec["reach"] == pytest.approx(float(np.linalg.norm(p.step)), rel=1e-5)


def test_release_options_are_checked():
    with pytest.raises(ValueError, match="release 'soon' is not one of window, reached"):
        RecoveryConfig(release="soon").validate()
    with pytest.raises(ValueError, match="reach_scale"):
        RecoveryConfig(release="reached", reach_scale=0.0).validate()
