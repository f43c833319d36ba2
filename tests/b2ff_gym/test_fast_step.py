"""The fast LIBERO step (``b2ff_gym.fast_step``) is bitwise LIBERO's own step, on a CI sample.

Every suite, scripted-expert and random actions, an injected failure of each type, a snapshot/restore
branch, and rendered images: after every step the observations, rewards, flags, info, MuJoCo state,
sensors and env snapshot of a ``fast_step=False`` env and a fast one must be equal bit for bit. The
same check at scale is ``benchmarks/fast_step_identity.py``.
"""

from __future__ import annotations

import numpy as np
import pytest

import b2ff_gym
from b2ff_gym import fast_step
from b2ff_gym.fast_step_check import Episode, Lockstep, tree_diff

# (suite, task, expert episode's failure, random episode's instance index in the test split)
SAMPLE = [
    ("Object", 2, {"type": "object_laydown", "bin": 0, "step": 40}, 1),
    ("Spatial", 0, {"type": "object_xy", "bin": 2, "step": 40}, 0),
    ("Goal", 7, {"type": "gripper_xy", "bin": 2, "step": 50}, 2),
    ("Long", 6, {"type": "gripper_xy", "bin": 0, "step": 45}, 5),
]


@pytest.mark.slow
@pytest.mark.ci_slow
@pytest.mark.parametrize(("suite", "task", "failure", "inst"), SAMPLE, ids=[s for s, *_ in SAMPLE])
def test_fast_step_is_bitwise_libero(suite, task, failure, inst):
    ls = Lockstep(suite, inject=True, obs_mode="state")
    try:
        # scripted expert through the injection, a snapshot before it and a random-action branch after
        options = {"task_id": task, "init_state_id": 0, "failure": failure}
        ep = Episode(options, actions="expert", steps=70, branch_at=30)
        out = ls.run(ep)
        assert out["failure"]["injected"], out["failure"]
        # random actions on a committed held-out instance (task switch: a model rebuild)
        instance = b2ff_gym.load_instances(suite, "test")[inst]
        out = ls.run(Episode({"instance": instance}, actions="random", steps=40, seed=inst))
        assert ls.compared >= 100
        stats = ls.fast.raw_env.env._b2ff_fast_step.stats
        assert stats["skipped_forwards"] > 0.8 * stats["substeps"] and stats["split_steps"] > 0.8 * stats["substeps"]
        assert not hasattr(ls.ref.raw_env.env, "_b2ff_fast_step")
    finally:
        ls.close()


@pytest.mark.slow
@pytest.mark.ci_slow
def test_fast_step_images_and_chunks_are_bitwise_libero():
    ls = Lockstep("Goal", inject=True, obs_mode="rgb+state", action_chunk=10, camera_height=64, camera_width=64)
    try:
        failure = {"type": "object_laydown", "bin": 1, "step": 30}
        ls.run(Episode({"task_id": 1, "init_state_id": 5, "failure": failure}, steps=8, branch_at=4))
        assert ls.compared == 1 + 8 + 1 + 4
    finally:
        ls.close()


@pytest.mark.slow
@pytest.mark.ci_slow
def test_lockstep_check_catches_an_inexact_shortcut(monkeypatch):
    """The check can fail: a skip that ignores MuJoCo's quaternion re-normalisation is caught."""

    def unchanged_without_renormalisation(self):
        return self._f1 is not None and self._inputs() == self._f1

    monkeypatch.setattr(fast_step.FastStep, "_unchanged", unchanged_without_renormalisation)
    ls = Lockstep("Goal", obs_mode="state")
    try:
        with pytest.raises(AssertionError, match="fast step differs"):
            ls.run(Episode({"task_id": 1, "init_state_id": 0}, steps=30))
    finally:
        ls.close()


def test_tree_diff_is_bitwise():
    assert tree_diff({"a": np.zeros(2)}, {"a": np.zeros(2)}) is None
    assert tree_diff({"a": np.zeros(2)}, {"a": -np.zeros(2)}) is not None  # -0.0: other bits
    assert tree_diff({"a": np.zeros(2)}, {"a": np.zeros(2, np.float32)}) is not None
    assert tree_diff([1.0, 2.0], [1.0, float(np.nextafter(2.0, 3.0))]) is not None  # one ulp
    assert tree_diff({"a": 1}, {"b": 1}) is not None
