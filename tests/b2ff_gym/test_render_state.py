"""``B2FFLiberoEnv.render_state``: poses written into the sim render like the real scene, IK reaches an
eef pose from other joints, and the sim is put back exactly."""

from __future__ import annotations

import numpy as np
import pytest

from b2ff_gym.env import B2FFLiberoEnv

MOVE = np.array([0.5, 0.3, -0.3, 0, 0, 0, -1.0], np.float32)


@pytest.fixture(scope="module")
def env():
    e = B2FFLiberoEnv("Object", task_id=0, obs_mode="rgb+state", camera_height=64, camera_width=64)
    yield e
    e.close()


def _diff(a, b) -> float:
    return float(np.abs(a.astype(np.int16) - b.astype(np.int16)).mean())


def test_render_state_reproduces_poses_and_ik_reaches_the_eef_pose(env):
    o0, _ = env.reset(options={"init_state_id": 0})
    for _ in range(30):
        o, *_ = env.step(MOVE)
    assert _diff(o["agentview_image"], o0["agentview_image"]) > 3  # the arm moved visibly
    same = env.render_state(o["state"], o["object_state"])
    assert _diff(same["agentview_image"], o["agentview_image"]) < 1.0
    # o_0's eef pose from the moved arm's joints: IK has to bring the arm back
    s = o0["state"].copy()
    s[9:16] = o["state"][9:16]
    back = env.render_state(s, o0["object_state"])
    assert _diff(back["agentview_image"], o0["agentview_image"]) < 1.0
    no_ik = env.render_state(s, o0["object_state"], solve_ik=False)
    assert _diff(no_ik["agentview_image"], o0["agentview_image"]) > 3


def test_render_state_leaves_the_episode_bitwise_unchanged(env, tree_equal):
    def run(render: bool):
        o, _ = env.reset(options={"init_state_id": 1})
        for t in range(12):
            if render and t % 4 == 0:
                moved = o["object_state"].copy()
                moved[:3] += 0.1
                env.render_state(o["state"], moved)
            o, *_ = env.step(MOVE)
        return o

    assert tree_equal(run(False), run(True))


def test_render_state_errors():
    e = B2FFLiberoEnv("Object", task_id=0, obs_mode="state")
    try:
        e.reset(options={"init_state_id": 0})
        with pytest.raises(RuntimeError, match="renderer"):
            e.render_state(np.zeros(16), np.zeros(1))
    finally:
        e.close()
