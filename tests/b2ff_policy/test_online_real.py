"""The shipped online-trigger calibration on real MuJoCo: it binds the reference policy of every shipped
suite, and on a real injected episode the trigger fires after the injection (ci_slow)."""

from __future__ import annotations

import pytest

pytest.importorskip("torch")

from b2ff_gym.instances import load_instances  # noqa: E402
from b2ff_policy.harness import EvalConfig, run_instance  # noqa: E402
from b2ff_policy.leaderboard import balanced  # noqa: E402
from b2ff_policy.online.calibration import SHIPPED, load  # noqa: E402
from b2ff_policy.policies import fingerprint, make_policy  # noqa: E402
from b2ff_policy.protocol import env_kwargs  # noqa: E402
from b2ff_policy.reference.policy import CHECKPOINTS  # noqa: E402
from b2ff_policy.triggers import make_trigger  # noqa: E402

SUITES = sorted(p.name for p in CHECKPOINTS.iterdir() if (p / "config.json").exists())


@pytest.mark.parametrize("suite", SUITES)
def test_the_shipped_calibration_binds_the_shipped_policy(suite):
    policy = make_policy("reference", suite)
    cal = load(SHIPPED, suite)
    assert cal.meta["policy_sha"] == fingerprint(policy)["sha"]
    assert cal.meta["placement_seeds"][0] == 300_000 and cal.meta["successful"] >= 2 * len(cal.meta["tasks"])
    trig = make_trigger("online", policy=policy, suite=suite)
    assert trig.enabled == cal.enabled and all(t > 0 for t in cal.thresholds.values())


@pytest.mark.parametrize("suite", SUITES)
def test_the_shipped_thresholds_are_its_stored_maxima_at_its_recorded_setting(suite):
    """The shipped thresholds come from the stored out-of-fold maxima at the setting recorded beside them
    (benchmarks/trigger_thresholds.py --write): a hand edit or a recalibration without re-thresholding shows."""
    from b2ff_policy.online.calibration import thresholds_from_maxima

    cal = load(SHIPPED, suite)
    q, m = cal.meta["config"]["quantile"], cal.meta["config"]["margin"]
    want = thresholds_from_maxima(cal.meta["out_of_fold_max"], q, m)
    assert cal.thresholds == pytest.approx(want, rel=1e-12)
    assert "trigger_thresholds.py" in cal.meta["rethresholded"]["why"]


@pytest.mark.slow
@pytest.mark.ci_slow
def test_the_online_trigger_fires_after_a_real_injection(cached_env):
    """A gripper push of the Object test split: the online trigger (TJ | GP | DL) stays quiet before the
    injection and fires at or after its chunk; the rows log every metric. The instance: of the first three
    pushes (balanced order), the one with a clear jump at the shipped thresholds (Table 1's board: TJ at
    2.1x its threshold in the injection's chunk, at most 0.65x before; the first push peaks at 0.9x)."""
    policy = make_policy("reference", "Object")
    pushes = [i for i in balanced(load_instances("Object", "test"), 0) if i["failure"]["type"] == "gripper_xy"]
    inst = pushes[2]
    assert inst["id"] == "object-test-002"
    env = cached_env("B2FFLibero-Object-Inject-v0", **env_kwargs(policy))
    (row,) = run_instance(env.unwrapped, policy, inst, EvalConfig(rules=("no-fix",), trigger="online"))
    assert row["injected"] and row["trigger"] == "online" and row["trigger_sha"]
    entry, f = row["recovery_entry"], row["f"]
    assert f is not None and entry <= f <= entry + 3, (entry, f)
    ks = [v["k"] for v in row["trigger_values"]]
    assert ks == list(range(1, len(ks) + 1)) and len(ks) > f
    assert {"tj", "gp", "dl", "tasktop4", "consistency", "knn-state"} <= set(row["trigger_values"][0])


@pytest.mark.slow
@pytest.mark.ci_slow
def test_a_standard_episode_runs_every_rule_and_the_online_trigger_branches_from_its_first_firing(cached_env):
    """``--split standard``: no failure is injected; with the online trigger every rule's episode is the
    nominal one up to the first firing (none: the nominal episode itself)."""
    policy = make_policy("reference", "Object")
    inst = next(i for i in load_instances("Object", "standard") if i["task_id"] == 2 and i["init_state_id"] == 0)
    env = cached_env("B2FFLibero-Object-Inject-v0", **env_kwargs(policy))
    rows = run_instance(env.unwrapped, policy, inst, EvalConfig(rules=("no-fix", "b2ff"), trigger="online"))
    nofix, b2ff = rows
    assert not nofix["injected"] and nofix["type"] == "none" and nofix["recovery_entry"] is None
    assert nofix["f"] == b2ff["f"]  # one shared prefix up to the first firing
    if b2ff["f"] is None:
        assert b2ff["modes"] == nofix["modes"] and b2ff["success"] == nofix["success"]
    else:
        assert b2ff["modes"][: b2ff["f"]] == nofix["modes"][: b2ff["f"]] and "a" in b2ff["modes"]
