"""The online trigger (App. B.2): its metric pool on synthetic proprio streams where the answer is known,
calibration, binding, and its plumbing through the RecoveryWrapper (observe, fork). Milliseconds, no MuJoCo."""

from __future__ import annotations

import numpy as np
import pytest
from fake_policies import DeterministicFake, FakeInjectEnv

from b2ff_policy.online import calibration as cal_mod
from b2ff_policy.online.calibration import CalibrationConfig, calibrate_suite, load, save
from b2ff_policy.online.metrics import ENABLED, METRICS, Trajectory
from b2ff_policy.policies import fingerprint
from b2ff_policy.recovery import RecoveryWrapper
from b2ff_policy.rollout import EpisodeHooks, run_episode
from b2ff_policy.rules import make_rule
from b2ff_policy.triggers import Forks, ObservesExecution, ReportsValues, make_trigger

L, T, J = 5, 24, 10  # chunk length, chunks per episode, the chunk where an anomaly starts


def stream(seed: int, anomaly: str | None = None, task: int = 0) -> Trajectory:
    """A reach-then-grasp episode: the eef moves ~1 cm per chunk toward a goal as commanded, the gripper
    opens, then closes on an object (4 cm) from chunk T/2. ``anomaly`` from chunk J: jump (the eef pushed
    8 cm mid-chunk), stall (no motion despite commands), miss (closes on nothing), reverse (commands
    flip sign every action), novel (the arm 15 cm off to the side), back (the arm back at its start)."""
    rng = np.random.default_rng(seed)
    p = np.array([0.0, 0.0, 0.9]) + rng.normal(0, 0.003, 3)
    start, goal = p.copy(), np.array([0.3, 0.1, 0.95])
    states, chunks = [], []
    for k in range(T + 1):
        s = np.zeros(16)
        closing = k > T // 2
        width = (0.0 if anomaly == "miss" and k > J else 0.04) if closing else 0.08
        width += rng.normal(0, 0.0008)
        s[:3], s[3:7], s[7], s[8] = p, (0, 0, 0, 1), width / 2, -width / 2
        s[9:16] = np.concatenate([p, 2 * p, [0.1]])
        states.append(s)
        if k == T:
            break
        d = goal - p
        u = np.tile(0.5 * d / max(np.linalg.norm(d), 1e-6), (L, 1)) + rng.normal(0, 0.02, (L, 3))
        if anomaly == "reverse" and k >= J:
            u = u * np.where(np.arange(L) % 2 == 0, 1.0, -1.0)[:, None] * 3
        a = np.zeros((L, 7))
        a[:, :3], a[:, 6] = u, (1.0 if k + 1 > T // 2 else -1.0)
        chunks.append(a)
        move = 0.004 * u.sum(0) + rng.normal(0, 0.0003, 3)
        if anomaly == "stall" and k >= J:
            move = rng.normal(0, 0.0003, 3)
        p = p + move
        if anomaly == "jump" and k == J:
            p = p + np.array([0.0, 0.08, 0.0])
        if anomaly == "novel" and k == J:
            p = p + np.array([0.0, -0.15, 0.05])
        if anomaly == "back" and k == J:
            p = start.copy()
    return Trajectory(task, np.asarray(states), np.asarray(chunks))


NOMINAL = [stream(s) for s in range(14)]
WHICH = {"jump": "tj", "stall": "dl", "miss": "gp", "reverse": "consistency", "novel": "knn-state", "back": "tasktop4"}


@pytest.fixture(scope="module")
def suite_cal():
    return calibrate_suite("Object", NOMINAL, CalibrationConfig(margin=1.5), {"policy_sha": "x"})


def first_crossing(cal, name: str, traj: Trajectory) -> int | None:
    s = METRICS[name]().scores(cal.params[name], traj)
    hit = np.flatnonzero(s > cal.thresholds[name])
    return int(hit[0]) + 1 if len(hit) else None  # k: chunks executed


@pytest.mark.parametrize("anomaly", list(WHICH))
def test_each_metric_fires_on_its_failure_after_it_starts(suite_cal, anomaly):
    k = first_crossing(suite_cal, WHICH[anomaly], stream(99, anomaly))
    assert k is not None and J <= k <= J + 4, (anomaly, k)


def test_a_nominal_stream_fires_nothing(suite_cal):
    for seed in (100, 101, 102):
        for name in METRICS:
            assert first_crossing(suite_cal, name, stream(seed)) is None, (seed, name)


def test_gp_ignores_a_command_that_changed_within_the_chunk(suite_cal):
    # a close sent only at the last action of the chunk before the grasp: the fingers are still open after
    # it (measured on Object task 3), so the chunk says nothing about either command's range
    late = stream(100)
    late.chunks[T // 2 - 1, -1, 6] = 1.0
    gp = METRICS["gp"]()
    assert gp.scores(suite_cal.params["gp"], late)[T // 2 - 1] == 0.0
    assert first_crossing(suite_cal, "gp", late) is None
    held = stream(100)  # the same opening under a close held for the whole chunk is out of range
    held.chunks[T // 2 - 1, :, 6] = 1.0
    assert first_crossing(suite_cal, "gp", held) == T // 2
    # a fitted bank keeps no transition chunks
    assert set(np.unique(gp.fit([late, *NOMINAL[:3]])["bank"][:, 2])) == {-1.0, 1.0}


def test_scores_are_causal_and_start_scores_the_tail(suite_cal):
    full = stream(99, "jump")
    for name, met in ((n, METRICS[n]()) for n in METRICS):
        s = met.scores(suite_cal.params[name], full)
        cut = Trajectory(full.task, full.states[: J + 1], full.chunks[:J])
        np.testing.assert_allclose(met.scores(suite_cal.params[name], cut), s[:J], err_msg=name)
        np.testing.assert_allclose(met.scores(suite_cal.params[name], full, start=T - 1), s[-1:], err_msg=name)


def test_thresholds_are_out_of_fold_maxima(suite_cal):
    cfg = CalibrationConfig()
    plain = calibrate_suite("Object", NOMINAL, cfg)
    for name in METRICS:
        mx = cal_mod.out_of_fold_maxima(name, NOMINAL, cfg.folds)
        assert plain.thresholds[name] == pytest.approx(max(mx))
        assert suite_cal.thresholds[name] == pytest.approx(1.5 * max(mx))
    knn = plain.params["knn-state"]
    in_fold = METRICS["knn-state"]().scores(knn, NOMINAL[0])
    assert in_fold.max() < 1e-9 < plain.thresholds["knn-state"]  # why out of fold: a state is its own neighbour
    with pytest.raises(ValueError, match="at least 2 successful"):
        calibrate_suite("Object", NOMINAL[:1], cfg)


def test_calibration_round_trips_and_keeps_other_suites(tmp_path, suite_cal):
    save([suite_cal], tmp_path, CalibrationConfig(margin=1.5))
    goal = calibrate_suite("Goal", NOMINAL, CalibrationConfig(), {"policy_sha": "y"})
    save([goal], tmp_path, CalibrationConfig())
    back = load(tmp_path, "Object")
    assert back.thresholds == suite_cal.thresholds and back.enabled == ENABLED["Object"]
    for m, arrays in suite_cal.params.items():
        for k, v in arrays.items():
            np.testing.assert_array_equal(back.params[m][k], v)
    assert load(tmp_path, "Goal").enabled == ENABLED["Goal"]
    with pytest.raises(ValueError, match="has no Long"):
        load(tmp_path, "Long")
    with pytest.raises(ValueError, match="run b2ff calibrate-trigger"):
        load(tmp_path / "nowhere", "Object")


def test_a_calibration_of_another_metric_version_is_refused(tmp_path, suite_cal):
    import json

    save([suite_cal], tmp_path, CalibrationConfig(margin=1.5))
    cfg = json.loads((tmp_path / "config.json").read_text())
    assert cfg["suites"]["Object"]["metric_versions"] == {m: METRICS[m].version for m in METRICS}
    cfg["suites"]["Object"]["metric_versions"]["gp"] = METRICS["gp"].version - 1
    (tmp_path / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match=r"another version of gp .*recalibrate"):
        load(tmp_path, "Object")
    del cfg["suites"]["Object"]["metric_versions"]  # made before metrics had versions: all of them v1
    (tmp_path / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match="another version of gp"):
        load(tmp_path, "Object")


def test_held_out_false_share_and_rethreshold(tmp_path, suite_cal):
    # two metrics, 4 trajectories: index parity folds {0, 2} and {1, 3}
    mx = {"a": [1.0, 2.0, 3.0, 4.0], "b": [0.0, 0.0, 0.0, 10.0]}
    assert cal_mod.thresholds_from_maxima(mx, 1.0, 2.0) == {"a": 8.0, "b": 20.0}
    # fold 0's thresholds (from 1, 3): a 4, b 10 -> traj 0 (1, 0) and 2 (3, 0) do not fire; fold 1's (from
    # 0, 2): a 3, b 0 -> traj 1 (a 2: no; b 0: no) no, traj 3 (a 4 > 3) fires
    assert cal_mod.heldout_false_share(mx, ("a", "b"), 1.0, 1.0) == 0.25
    assert cal_mod.heldout_false_share(mx, ("a",), 1.0, 0.5) == 0.75  # fold 0 at a 2: traj 2; fold 1 at 1.5: 1, 3
    with pytest.raises(ValueError, match="margin"):
        cal_mod.heldout_false_share(mx, ("a",), 1.0, 0.0)
    src = save([suite_cal], tmp_path / "src", CalibrationConfig())
    out = cal_mod.rethreshold(src, tmp_path / "out", {"Object": (1.0, 3.0)}, "a test")
    back, orig = load(out, "Object"), load(src, "Object")
    for m, t in orig.thresholds.items():  # calibrated at margin 1.5: now twice that (the maxima are rounded)
        assert back.thresholds[m] == pytest.approx(2.0 * t, rel=1e-5)
    for m, arrays in orig.params.items():
        for k, v in arrays.items():
            np.testing.assert_array_equal(back.params[m][k], v)
    assert back.meta["rethresholded"]["why"] == "a test" and back.meta["config"]["margin"] == 3.0
    assert cal_mod.calibration_sha(out) != cal_mod.calibration_sha(src)
    with pytest.raises(ValueError, match="has no Long"):
        cal_mod.rethreshold(src, tmp_path / "x", {"Long": (1.0, 1.0)}, "")


def bound_trigger(tmp_path, policy, **kw):
    cal = calibrate_suite("Object", NOMINAL, CalibrationConfig(margin=1.5), {"policy_sha": fingerprint(policy)["sha"]})
    save([cal], tmp_path, CalibrationConfig(margin=1.5))
    return make_trigger("online", calibration=str(tmp_path), policy=policy, suite="Object", **kw)


def feed(trig, traj: Trajectory, upto: int, info: dict) -> list[int | None]:
    """observe the first observation, then chunks 1..upto with their results, as the wrapper does; index
    before each next decision point."""
    out = []
    trig.observe(0, None, {"state": traj.states[0]}, info)
    for k in range(upto):
        trig.observe(k + 1, traj.chunks[k], {"state": traj.states[k + 1]}, info)
        out.append(trig.index(k + 2, {"state": traj.states[k + 1]}, info))
    return out


def test_online_trigger_ors_its_metrics_and_reads_no_failure_info(tmp_path):
    trig = bound_trigger(tmp_path, DeterministicFake())
    assert isinstance(trig, ObservesExecution) and isinstance(trig, Forks) and isinstance(trig, ReportsValues)
    assert trig.enabled == ("tj", "gp", "dl")
    jump = stream(99, "jump")
    leaky = {"task_id": 0, "failure": {"injected": True, "sim_step": 0}, "recovery_entry": 1}
    got = feed(trig, jump, T, leaky)
    f = next(x for x in got if x is not None)
    assert f == J + 1  # the chunk during which the eef was pushed
    assert trig.index(T + 1, {"state": jump.states[T]}, leaky) == trig.index(
        T + 1, {"state": jump.states[T]}, {"task_id": 0}
    )
    clean = make_trigger("online", calibration=str(tmp_path), policy=DeterministicFake(), suite="Object")
    assert feed(clean, jump, T, {"task_id": 0}) == got  # unchanged without the failure keys in info
    assert clean.values() == trig.values() and [v["k"] for v in trig.values()] == list(range(1, T + 1))
    only_dl = bound_trigger(tmp_path, DeterministicFake(), metrics=("dl",))
    assert all(x is None for x in feed(only_dl, jump, T, {"task_id": 0}))  # a jump is no stall


def test_online_trigger_fork_is_exact(tmp_path):
    trig = bound_trigger(tmp_path, DeterministicFake())
    traj = stream(5, "stall")
    feed(trig, traj, 8, {"task_id": 0})
    twin = trig.fork()
    a = [trig.index(9, {"state": traj.states[8]}, {"task_id": 0})]
    b = [twin.index(9, {"state": traj.states[8]}, {"task_id": 0})]
    for k in range(8, T - 1):
        for t, out in ((trig, a), (twin, b)):
            t.observe(k + 1, traj.chunks[k], {"state": traj.states[k + 1]}, {"task_id": 0})
            out.append(t.index(k + 2, {"state": traj.states[k + 1]}, {"task_id": 0}))
    assert a == b and trig.values() == twin.values() and any(x is not None for x in a)
    lone = trig.fork()
    lone.observe(T, traj.chunks[-1], {"state": traj.states[-1]}, {"task_id": 0})
    assert len(trig.chunks) == T - 1 and len(lone.chunks) == T  # the fork's history is its own
    with pytest.raises(ValueError, match="in order"):
        trig.observe(T + 3, traj.chunks[-1], {"state": traj.states[-1]}, {"task_id": 0})


def test_bind_names_the_fix(tmp_path):
    class RGBOnly(DeterministicFake):
        obs_mode = "rgb"

    with pytest.raises(ValueError, match="obs_mode 'rgb'"):
        bound_trigger(tmp_path, RGBOnly())
    bound_trigger(tmp_path, DeterministicFake())

    class Other(DeterministicFake):
        pass

    with pytest.raises(ValueError, match="calibrate-trigger --policy"):
        make_trigger("online", calibration=str(tmp_path), policy=Other(), suite="Object")
    with pytest.raises(ValueError, match="unknown trigger metric 'dll'"):
        make_trigger("online", metrics=("dll",))
    with pytest.raises(RuntimeError, match="not bound"):
        make_trigger("online").index(2, {"state": np.zeros(16)}, {})


class Recorder:
    """A stateful trigger that records what the wrapper shows it, and never fires."""

    name = "recorder"

    def __init__(self) -> None:
        self.seen: list[tuple[int, np.ndarray]] = []

    def reset(self) -> None:
        self.seen = []

    def observe(self, t, chunk, obs, info) -> None:
        self.seen.append((t, None if chunk is None else np.asarray(chunk).copy(), obs["state"].copy()))

    def index(self, t, obs, info):
        assert len(self.seen) == t and self.seen[-1][0] == t - 1
        return None

    def fork(self):
        r = Recorder()
        r.seen = list(self.seen)
        return r


def test_the_wrapper_shows_the_trigger_each_executed_chunk_after_noise():
    rec = Recorder()
    w = RecoveryWrapper(DeterministicFake(), make_rule("no-fix"), rec)
    env = FakeInjectEnv(horizon=40)
    obs, info = env.reset()
    w.reset("fake")
    ran = []

    def noise(a, info):
        b = a + 0.25
        ran.append(b.copy())
        return b

    states = [obs["state"].copy()]

    class Keep(EpisodeHooks):
        def on_decision(self, obs, info):
            states.append(obs["state"].copy())

    run_episode(env, w, obs, info, noise=noise, hooks=Keep())
    assert [t for t, _, _ in rec.seen] == list(range(len(ran) + 1))  # the first observation, then every chunk
    for (_, seen, _), executed in zip(rec.seen[1:], ran, strict=True):
        np.testing.assert_array_equal(seen, executed)  # the chunk the env ran, the last one included
    for (_, _, state), result in zip(rec.seen, states, strict=True):
        np.testing.assert_array_equal(state, result)  # with what it led to
    twin = w.fork(make_rule("no-fix"))
    assert twin.trigger is not rec and twin.trigger.seen == rec.seen


def _row(vals, entry, ftype="gripper_xy"):
    return {
        "type": ftype,
        "recovery_entry": entry,
        "trigger_values": [{"k": k + 1, "tj": v, "dl": 0.0} for k, v in enumerate(vals)],
    }


def test_detector_counts_detection_delay_early_and_false_triggers():
    from b2ff_policy.online.detector import OR, outcome, suite_detector

    s = np.asarray([0.1, 0.2, 5.0, 0.3, 7.0])
    assert outcome(s, 1.0, 3) == {"k": 3, "detected": True, "early": False, "delay": 0}
    assert outcome(s, 1.0, 2) == {"k": 3, "detected": True, "early": False, "delay": 1}
    assert outcome(s, 1.0, 4)["early"] and not outcome(s, 1.0, 4)["detected"]  # fired before: the window is spent
    assert outcome(s, 9.0, 3) == {"k": None, "detected": False, "early": False, "delay": None}
    injected = [_row([0.1, 0.2, 5.0, 0.3], 3), _row([0.1, 4.0, 0.2, 0.2], 3, "object_xy"), _row([0.1] * 4, 2)]
    nominal = [_row([0.1, 0.3, 0.2], None), _row([0.2, 1.5, 0.1], None)]
    d = suite_detector(injected, nominal, ("tj", "dl"), {"tj": 1.0, "dl": 1.0}, ("gripper_xy", "object_xy"))
    tj = d["tj"]
    assert tj["per_type"]["gripper_xy"]["detected"] == 0.5 and tj["per_type"]["object_xy"]["early"] == 1.0
    assert tj["per_type"]["all"]["delay_median"] == 0.0 and tj["false_trigger_share"] == 0.5
    assert d[OR]["per_type"]["all"]["detected"] == pytest.approx(1 / 3)  # the OR of tj and a silent dl is tj
    assert 0.0 <= tj["auc"] <= 1.0 and tj["roc"]["fpr"][0] == 0.0 and tj["roc"]["fpr"][-1] == 1.0
    perfect = suite_detector([_row([0.1, 9.0], 2)], [_row([0.1, 0.2], None)], ("tj",), {"tj": 1.0}, ("gripper_xy",))
    assert perfect["tj"]["auc"] == pytest.approx(1.0)


def test_calibration_rollouts_start_from_sampled_placements_only(monkeypatch, tmp_path):
    """Calibration never reads the standard init states (they measure false triggers) nor a test instance."""
    import b2ff_gym.env
    from b2ff_policy.online import collect

    seen = []

    class Env(FakeInjectEnv):
        def __init__(self, suite, task_id=None, **kw):
            super().__init__(L=5, horizon=30)
            self.task = task_id

        def reset(self, seed=None, options=None):
            seen.append(dict(options))
            obs, info = super().reset(seed=seed, options=options)
            return obs, info | {"task_id": self.task}

        def close(self):
            pass

    monkeypatch.setattr(b2ff_gym.env, "B2FFLiberoEnv", Env)
    monkeypatch.setattr(collect, "make_policy", lambda spec, suite: DeterministicFake())
    rows = collect._run_task(("fake", "Object", 3, [0, 1, 2], "exact"))
    assert seen == [{"task_id": 3, "placement_seed": collect.CALIBRATION_SEED_BASE + r} for r in range(3)]
    assert all(len(r["states"]) == len(r["chunks"]) + 1 for r in rows)
    from b2ff_gym.demos import PLACEMENT_SEED_BASE
    from b2ff_policy.reference.takeovers import TAKEOVER_SEED_BASE

    assert collect.CALIBRATION_SEED_BASE > TAKEOVER_SEED_BASE + 10_000 > PLACEMENT_SEED_BASE + 10_000  # disjoint seeds
