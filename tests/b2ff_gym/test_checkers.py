"""Every registered id passes Gymnasium's and Stable-Baselines3's env checkers, with default kwargs."""

from __future__ import annotations

import warnings

import gymnasium as gym
import pytest
from gymnasium.utils.env_checker import check_env

import b2ff_gym


def _check(env_id: str, **kwargs) -> None:
    from stable_baselines3.common import env_checker as sb3_checker

    env = gym.make(env_id, disable_env_checker=True, **kwargs)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # checker advice on image layout etc. is not a failure
            check_env(env.unwrapped, skip_render_check=True)
            sb3_checker.check_env(env.unwrapped, warn=False)
    finally:
        env.close()


@pytest.mark.parametrize("env_id", b2ff_gym.ENV_IDS)
def test_env_checkers(env_id):
    # A fixed task keeps the checkers' many seeded resets from rebuilding a model (2-5 s) each time.
    _check(env_id, task_id=b2ff_gym.ENV_IDS.index(env_id) % 10)


@pytest.mark.slow
def test_env_checker_padded_multitask_obs():
    _check("B2FFLibero-Long-Inject-v0", obs_mode="state")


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
