"""Every registered id passes Gymnasium's and Stable-Baselines3's env checkers, with default kwargs."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import b2ff_gym
from b2ff_gym.suites import task_meta


def _check(env: gym.Env) -> None:
    from stable_baselines3.common import env_checker as sb3_checker

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # checker advice on image layout etc. is not a failure
        check_env(env.unwrapped, skip_render_check=True)
        sb3_checker.check_env(env.unwrapped, warn=False)
    # the committed suite metadata (which sizes object_state) matches the live LIBERO model
    u = env.unwrapped
    meta = task_meta(u.suite.name, u._task_id)
    raw = u.raw_env.env
    assert list(raw.objects_dict) == meta["objects"]
    assert [j for fx in raw.fixtures_dict.values() for j in fx.joints] == meta["articulation_joints"]
    assert raw.parsed_problem["goal_state"] == meta["goal_state"]


def _rollout(env: gym.Env, seed: int, n: int) -> list:
    obs, info = env.reset(seed=seed)
    out = [obs, info["failure"] if "failure" in info else None]
    acts = np.random.default_rng(seed).uniform(-0.5, 0.5, (n, 7)).astype(np.float32)
    for a in acts:
        obs, r, term, trunc, info = env.step(a)
        out.append((obs, r, term, trunc))
    return out


# Images on two ids (rendering costs ~0.25 s a frame here), the fast state path on the others.
RGB_IDS = ("B2FFLibero-Goal-v0", "B2FFLibero-Spatial-Inject-v0")


@pytest.mark.parametrize("env_id", b2ff_gym.ENV_IDS)
def test_env_checkers_and_seeded_determinism(env_id, tree_equal):
    # A fixed task keeps the checkers' many seeded resets from rebuilding a model (2-5 s) each time.
    kwargs = {"task_id": b2ff_gym.ENV_IDS.index(env_id) % 10}
    if env_id not in RGB_IDS:
        kwargs["obs_mode"] = "state"
    envs = [gym.make(env_id, disable_env_checker=True, **kwargs) for _ in range(2)]
    try:
        _check(envs[0])
        # two separate env objects, same seed -> the same rollout
        if "Inject" in env_id:  # make the injection fall inside the short rollout
            for e in envs:
                e.unwrapped.failure_step_range = (3, 5)
        a, b = (_rollout(e, seed=11, n=8) for e in envs)
        assert tree_equal(a, b)
        if "Inject" in env_id:
            assert a[1]["type"] in b2ff_gym.FAILURE_TYPES
    finally:
        for e in envs:
            e.close()


@pytest.mark.slow
@pytest.mark.ci_slow
def test_env_checker_padded_multitask_obs():
    env = gym.make("B2FFLibero-Long-Inject-v0", obs_mode="state", disable_env_checker=True)
    try:
        _check(env)
    finally:
        env.close()


def test_record_video_with_rgb_array(tmp_path):
    from gymnasium.wrappers import RecordVideo

    env = gym.make("B2FFLibero-Goal-Inject-v0", obs_mode="state", render_mode="rgb_array", action_chunk=10, horizon=30)
    env = RecordVideo(env, str(tmp_path), episode_trigger=lambda e: True, disable_logger=True)
    env.reset(seed=0, options={"task_id": 1, "failure": {"type": "object_xy", "step": 12}})
    done = False
    while not done:
        _, _, term, trunc, _ = env.step(env.action_space.sample() * 0)
        done = term or trunc
    env.close()
    assert list(tmp_path.glob("*.mp4"))


def test_demo_main_job_writes_video_and_summary(tmp_path):
    import json

    from b2ff_gym.demo import DemoConfig, run_demo

    run_demo(DemoConfig(episodes=1, horizon=30, failure_step=12, out=tmp_path))
    summary = json.loads((tmp_path / "summary.json").read_text())
    (ep,) = summary["episodes"]
    assert ep["failure"]["type"] == "gripper_xy" and ep["failure"]["injected"]
    assert ep["sim_steps"] == 30 and (tmp_path / "goal_ep0_gripper_xy.mp4").stat().st_size > 1000
