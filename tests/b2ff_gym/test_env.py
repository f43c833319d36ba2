"""Real-MuJoCo tests of B2FFLiberoEnv: API, determinism, chunking, injection, snapshot/restore."""

from __future__ import annotations

import pickle

import gymnasium as gym
import numpy as np
import pytest

from b2ff_gym.env import B2FFLiberoEnv
from b2ff_gym.failures import FAILURE_BINS
from b2ff_gym.inject import tilt_deg
from b2ff_gym.instances import load_instances
from b2ff_gym.suites import NUM_SETTLE_STEPS, task_meta

GOAL_INJECT = "B2FFLibero-Goal-Inject-v0"
TASK = 1  # "put the bowl on the stove": a movable goal object


def _actions(seed: int, n: int) -> np.ndarray:
    a = np.random.default_rng(seed).normal(0, 0.4, (n, 7)).astype(np.float32)
    a[:, 3:6] = 0.0
    return np.clip(a, -1, 1)


def test_obs_layout_and_info(cached_env):
    env = cached_env(GOAL_INJECT, obs_mode="state", action_chunk=10)
    obs, info = env.reset(seed=0, options={"task_id": TASK, "failure": None})
    assert env.observation_space.contains(obs)
    meta = task_meta("Goal", TASK)
    assert info["instruction"] == meta["instruction"] and info["task_id"] == TASK
    assert info["object_names"] == meta["objects"] == env.unwrapped.object_names
    n = len(meta["objects"])
    assert info["object_mask"].sum() == n
    # slot i = pos(3) + quat xyzw(4); padded slots are zero
    raw = env.unwrapped.raw_env.env
    pos0 = raw.sim.data.body_xpos[raw.obj_body_id[meta["objects"][0]]]
    np.testing.assert_allclose(obs["object_state"][:3], pos0, atol=1e-6)
    assert not obs["object_state"][n * 7 : env.unwrapped.n_object_slots * 7].any()
    eef = raw.sim.data.site_xpos[raw.robots[0].eef_site_id]
    np.testing.assert_allclose(obs["state"][:3], eef, atol=1e-6)
    assert info["failure"] is None and info["recovery_entry"] is None


def test_fixed_task_has_exact_object_state(cached_env):
    env = cached_env("B2FFLibero-Goal-v0", obs_mode="state", task_id=TASK)
    meta = task_meta("Goal", TASK)
    assert env.observation_space["object_state"].shape == (7 * len(meta["objects"]) + len(meta["articulation_joints"]),)
    obs, info = env.reset(seed=0)
    assert info["task_id"] == TASK and env.observation_space.contains(obs)
    with pytest.raises(ValueError, match="fixed task_id"):
        env.reset(options={"task_id": 2})


def test_same_seed_same_episode_bit_for_bit(cached_env, tree_equal):
    # Two different env objects, and the second one after an unrelated episode.
    a = cached_env(GOAL_INJECT, obs_mode="state", action_chunk=10)
    b = gym.make(GOAL_INJECT, obs_mode="state", action_chunk=10)
    try:
        b.reset(seed=99, options={"task_id": TASK})
        b.step(_actions(5, 10))
        acts = _actions(1, 60)
        runs = []
        for env in (a, b):
            obs, info = env.reset(seed=7, options={"task_id": TASK, "failure": {"type": "object_xy", "step": 25}})
            trace = [(obs, info)]
            for k in range(6):
                obs, r, term, trunc, info = env.step(acts[10 * k : 10 * k + 10])
                trace.append((obs, info))
            runs.append(trace)
        assert runs[0][-1][1]["failure"]["injected"]
        assert tree_equal(runs[0], runs[1])
    finally:
        b.close()


def test_chunked_step_equals_single_steps(cached_env, tree_equal):
    chunked = cached_env(GOAL_INJECT, obs_mode="state", action_chunk=10)
    single = cached_env(GOAL_INJECT, obs_mode="state")
    acts = _actions(2, 30)
    opts = {"task_id": TASK, "init_state_id": 3, "failure": {"type": "gripper_xy", "bin": 0, "step": 15}}
    chunked.reset(seed=3, options=opts)
    single.reset(seed=3, options=opts)
    for k in range(3):
        obs_c, _, _, _, info_c = chunked.step(acts[10 * k : 10 * k + 10])
        for a in acts[10 * k : 10 * k + 10]:
            obs_s, _, _, _, info_s = single.step(a)
    assert info_c["sim_steps"] == 10 and info_s["sim_steps"] == 1
    assert tree_equal(obs_c, obs_s)
    assert info_c["episode_sim_steps"] == info_s["episode_sim_steps"] == 30
    fc, fs = info_c["failure"], info_s["failure"]
    assert fc["injected"] and tree_equal(fc, fs)
    # App. B.1: injected at the end of sim step 15 -> first decision after it is chunk 2 (L=10)
    assert info_c["recovery_entry"] == 2 and info_s["recovery_entry"] == 2


def test_truncation_counts_sim_steps_not_calls(cached_env):
    env = cached_env("B2FFLibero-Goal-v0", obs_mode="state", action_chunk=7, horizon=20)
    env.reset(seed=0, options={"task_id": TASK})
    steps = []
    trunc = False
    while not trunc:
        _, _, term, trunc, info = env.step(np.zeros((7, 7)))
        assert not term
        steps.append(info["sim_steps"])
    assert steps == [7, 7, 6] and info["episode_sim_steps"] == 20
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros((7, 7)))


def _measure(env, ftype, fbin, init_state_id=0):
    """Inject at a chunk boundary under hold actions; measure the change from the observations."""
    hold = np.zeros((10, 7), np.float32)
    hold[:, -1] = -1
    obs0, info = env.reset(
        seed=fbin,
        options={"task_id": TASK, "init_state_id": init_state_id, "failure": {"type": ftype, "bin": fbin, "step": 20}},
    )
    obs_a, *_ = env.step(hold)
    obs_b, _, _, _, info = env.step(hold)  # the injection happens at the end of this chunk
    return obs_a, obs_b, info["failure"]


@pytest.mark.parametrize("fbin", range(3))
def test_gripper_xy_lands_in_bin(cached_env, fbin):
    env = cached_env(GOAL_INJECT, obs_mode="state", action_chunk=10)
    obs_a, obs_b, f = _measure(env, "gripper_xy", fbin)
    assert f["injected"], f
    moved = np.linalg.norm(obs_b["state"][:2] - obs_a["state"][:2])
    lo, hi = FAILURE_BINS["gripper_xy"][fbin]
    assert lo <= f["applied"]["magnitude_m"] <= hi
    assert abs(moved - f["applied"]["magnitude_m"]) < 0.003  # only hold-drift beyond the push


@pytest.mark.parametrize("fbin", range(3))
def test_object_xy_lands_in_bin(cached_env, fbin):
    env = cached_env(GOAL_INJECT, obs_mode="state", action_chunk=10)
    obs_a, obs_b, f = _measure(env, "object_xy", fbin)
    assert f["injected"] and f["object"] == "akita_black_bowl_1"
    slot = env.unwrapped.object_names.index(f["object"])
    moved = np.linalg.norm(
        obs_b["object_state"][7 * slot : 7 * slot + 2] - obs_a["object_state"][7 * slot : 7 * slot + 2]
    )
    lo, hi = FAILURE_BINS["object_xy"][fbin]
    assert lo <= moved <= hi
    assert abs(moved - f["applied"]["magnitude_m"]) < 1e-5


@pytest.mark.parametrize("fbin", range(2))
def test_object_laydown_lands_in_bin(cached_env, fbin):
    env = cached_env(GOAL_INJECT, obs_mode="state", action_chunk=10)
    obs_a, obs_b, f = _measure(env, "object_laydown", fbin)
    assert f["injected"], f
    lo, hi = FAILURE_BINS["object_laydown"][fbin]
    assert lo <= f["applied"]["tilt_deg"] <= hi
    slot = env.unwrapped.object_names.index(f["object"])
    xyzw_a, xyzw_b = (
        obs_a["object_state"][7 * slot + 3 : 7 * slot + 7],
        obs_b["object_state"][7 * slot + 3 : 7 * slot + 7],
    )
    settled = tilt_deg(np.roll(xyzw_a, 1).astype(np.float64), np.roll(xyzw_b, 1).astype(np.float64))
    assert settled >= 20.0  # it stays laid down, even when a round base rolls partly back
    # obs come from robosuite observables, sampled up to one physics substep before the step ends
    assert abs(settled - f["applied"]["settled_tilt_deg"]) < 2.0


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"failure": {"type": "grip"}}, "gripper_xy, object_xy, object_laydown"),
        ({"failure": {"type": "object_xy", "bin": 3}}, r"\[0, 1, 2\]"),
        ({"failure": {"type": "object_laydown", "bin": 2}}, r"\[0, 1\]"),
        ({"failure": {"type": "object_xy", "bin": 0, "magnitude_m": 0.05}}, "outside the allowed range"),
        ({"failure": {"type": "gripper_xy", "object": "plate_1"}}, "only applies"),
        ({"failure": {"type": "object_xy", "object": "teapot"}}, "not one of the task's objects"),
        ({"failure": {"type": "object_xy", "angle_deg": 80}}, "do not apply"),
        ({"failure": {"type": "object_xy", "step": 0}}, "1..299"),
        ({"failure": {"typ": "object_xy"}}, "unknown failure key"),
        ({"task_id": 12}, "0..9"),
        ({"init_state_id": 50}, "0..49"),
        ({"seed": 3}, "unknown reset option"),
        ({"instance": load_instances("Object", "test")[0]}, "does not match"),
        ({"instance": {"task_id": 1}}, "instance must be a dict"),
        ({"task_id": 0, "failure": {"type": "object_xy"}}, "no movable goal object"),
    ],
)
def test_invalid_reset_options_raise(cached_env, options, match):
    env = cached_env(GOAL_INJECT, obs_mode="state", action_chunk=10)
    if "instance" not in options:
        options = {"task_id": TASK, **options}
    with pytest.raises(ValueError, match=match):
        env.reset(seed=0, options=options)


def test_sampled_failures_fit_the_task(cached_env):
    env = cached_env(GOAL_INJECT, obs_mode="state", action_chunk=10)
    # task 7 "turn on the stove" has no movable goal object: only gripper pushes are sampled
    types = {env.reset(seed=s, options={"task_id": 7})[1]["failure"]["type"] for s in range(12)}
    assert types == {"gripper_xy"}
    types = {env.reset(seed=s, options={"task_id": TASK})[1]["failure"]["type"] for s in range(12)}
    assert types == {"gripper_xy", "object_xy", "object_laydown"}


def test_invalid_actions_and_standard_env_failure_raise(cached_env):
    env = cached_env(GOAL_INJECT, obs_mode="state", action_chunk=10)
    env.reset(seed=0, options={"task_id": TASK})
    with pytest.raises(ValueError, match=r"\(10, 7\)"):
        env.step(np.zeros(7))
    bad = np.zeros((10, 7))
    bad[3, 2] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        env.step(bad)
    std = cached_env("B2FFLibero-Goal-v0", obs_mode="state")
    with pytest.raises(ValueError, match="Inject"):
        std.reset(options={"task_id": TASK, "failure": {"type": "object_xy"}})


def test_gym_make_env_survives_a_failed_first_reset():
    """Issue 17: a reset that raises as the first call used to leave gymnasium's passive checker without
    data, and a later good step died with "cannot unpack non-iterable NoneType". The ids are registered
    with the passive checker off (the env validates its own inputs; test_checkers runs the full checker)."""
    env = gym.make("B2FFLibero-Object-Inject-v0", obs_mode="state", task_id=0, action_chunk=10)
    try:
        with pytest.raises(ValueError, match="failure"):
            env.reset(seed=0, options={"failure": {"type": "no_such_failure"}})
        obs, info = env.reset(seed=0)
        with pytest.raises(ValueError, match="NaN"):
            env.step(np.full((10, 7), np.nan, np.float32))
        with pytest.raises(ValueError, match=r"\(10, 7\)"):
            env.step(np.zeros((3, 7), np.float32))
        obs, reward, term, trunc, info = env.step(np.zeros((10, 7), np.float32))
        assert info["episode_sim_steps"] == 10 and obs["state"].shape == (16,)
    finally:
        env.close()


def test_snapshot_restore_bitwise_over_branches(cached_env, tree_equal):
    env = cached_env(GOAL_INJECT, action_chunk=5, render_mode="rgb_array")
    env.reset(seed=4, options={"task_id": TASK, "failure": {"type": "object_laydown", "step": 18}})
    env.step(_actions(3, 5))
    snap = pickle.loads(pickle.dumps(env.unwrapped.snapshot()))
    acts = _actions(4, 20)
    # the original continuation, then three restored branches
    branches = []
    for k in range(4):
        if k:
            obs, info = env.unwrapped.restore(snap)
        trace = []
        for j in range(4):
            obs, r, term, trunc, info = env.step(acts[5 * j : 5 * j + 5])
            trace.append((obs, term, trunc, info))
        trace.append(env.unwrapped.raw_env.env.sim.data.qpos.copy())
        trace.append(env.render())
        branches.append(trace)
    assert branches[0][3][3]["failure"]["injected"]  # the branches cross the injection
    for other in branches[1:]:
        assert tree_equal(branches[0], other)
    # another branch with different actions really differs (the check can fail)
    env.unwrapped.restore(snap)
    for j in range(4):
        obs, *_ = env.step(-acts[5 * j : 5 * j + 5])
    assert not np.array_equal(obs["state"], branches[0][3][0]["state"])


def test_images_upright_and_sized(cached_env):
    env = cached_env("B2FFLibero-Goal-v0", camera_height=96, camera_width=112)
    obs, _ = env.reset(seed=0, options={"task_id": TASK})
    for key in ("agentview_image", "wrist_image"):
        assert obs[key].shape == (96, 112, 3) and obs[key].dtype == np.uint8
    img = obs["agentview_image"].astype(float)
    # agentview looks from the table's far end at the robot: the bright table top fills the lower half
    assert img[48:].mean() > img[:20].mean()
    assert NUM_SETTLE_STEPS == 10


def test_restore_switches_task_and_rejects_other_suites(cached_env, tree_equal):
    env = cached_env(GOAL_INJECT, obs_mode="state", action_chunk=10)
    env.reset(seed=2, options={"task_id": TASK, "failure": None})
    env.step(_actions(6, 10))
    snap = env.unwrapped.snapshot()
    acts = _actions(7, 20)
    first = [env.step(acts[:10])[0], env.step(acts[10:])[0]]
    env.reset(seed=2, options={"task_id": 4, "failure": None})  # another model
    obs, info = env.unwrapped.restore(snap)
    assert info["task_id"] == TASK
    assert tree_equal(first, [env.step(acts[:10])[0], env.step(acts[10:])[0]])
    other = cached_env("B2FFLibero-Object-v0", obs_mode="state", task_id=0)
    with pytest.raises(ValueError, match="suite 'Goal'"):
        other.unwrapped.restore(snap)


def test_env_kwargs_restrict_sampling(cached_env):
    env = cached_env(
        GOAL_INJECT,
        obs_mode="state",
        action_chunk=10,
        failure_types=("object_xy",),
        failure_bins={"object_xy": (2,)},
        failure_step_range=(11, 12),
    )
    for s in range(5):
        f = env.reset(seed=s, options={"task_id": TASK})[1]["failure"]
        assert (f["type"], f["bin"]) == ("object_xy", 2) and f["step"] in (11, 12)
        assert 0.05 <= f["requested"]["magnitude_m"] <= 0.06
    with pytest.raises(ValueError, match="grip"):
        cached_env(GOAL_INJECT, failure_types=("grip",))


def test_rejected_attempts_leave_no_trace(cached_env, tree_equal, monkeypatch):
    """When every direction is rejected, the episode continues exactly as if nothing was tried."""
    env = cached_env(GOAL_INJECT, obs_mode="state", action_chunk=10)
    acts = _actions(8, 30)

    def run(failure):
        env.reset(seed=5, options={"task_id": TASK, "init_state_id": 2, "failure": failure})
        return [env.step(acts[10 * k : 10 * k + 10]) for k in range(3)]

    clean = run(None)
    import b2ff_gym.inject as inject_module

    monkeypatch.setattr(inject_module, "in_bin", lambda *a: False)  # reject after the push / settling
    for ftype in ("gripper_xy", "object_xy"):
        tried = run({"type": ftype, "step": 12})
        f = tried[-1][4]["failure"]
        assert not f["injected"] and len(f["attempts"]) == 12 and "error" in f
        assert tried[-1][4]["recovery_entry"] is None
        assert tree_equal([t[0] for t in clean], [t[0] for t in tried])


def test_task_cache_switches_back_without_a_build_and_the_same_episodes(cached_env, tree_equal):
    env = cached_env(GOAL_INJECT, obs_mode="state", action_chunk=10, task_cache=2).unwrapped
    fresh = cached_env(GOAL_INJECT, obs_mode="state", action_chunk=10).unwrapped  # task_cache=1: closes on a switch
    options = {"task_id": TASK, "init_state_id": 3, "failure": {"type": "object_xy", "bin": 1, "step": 40}}
    acts = _actions(9, 80)

    def episode(e):
        out = [e.reset(seed=4, options=options)]
        out += [e.step(acts[k : k + 10]) for k in range(0, 80, 10)]
        return out, e.snapshot()

    first, snap = episode(env)
    raw = env.raw_env
    env.reset(seed=0, options={"task_id": 4, "failure": None})  # a second model, the first kept
    assert env.raw_env is not raw
    again, snap2 = episode(env)  # back on TASK: the kept model
    assert env.raw_env is raw
    fresh.reset(seed=0, options={"task_id": 4, "failure": None})
    built, _ = episode(fresh)  # a switch that builds
    assert tree_equal(first, again) and tree_equal(first, built)
    assert snap.mj_state.tobytes() == snap2.mj_state.tobytes()
    env.reset(seed=0, options={"task_id": 5, "failure": None})  # a third: the least recently used (4) is closed
    assert set(env._built) == {TASK}
    with pytest.raises(ValueError, match="task_cache 0 must be a positive int"):
        B2FFLiberoEnv("Goal", task_cache=0)
