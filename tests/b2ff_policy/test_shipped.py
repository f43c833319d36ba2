"""The shipped reference-policy checkpoint: it loads, conforms, and solves an easy real episode."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")

import b2ff_policy  # noqa: E402
from b2ff_policy.checker import check_foresight_policy  # noqa: E402
from b2ff_policy.reference.policy import ReferencePolicy  # noqa: E402
from b2ff_policy.rollout import run_policy_episode  # noqa: E402

CKPT = Path(b2ff_policy.__file__).parent / "checkpoints" / "Object"


def test_shipped_object_checkpoint_conforms_and_solves_a_held_out_episode(cached_env):
    """Trained on sampled placements only, so init state 0 is held out; deterministic rollout."""
    p = ReferencePolicy.load(CKPT)
    assert p.meta["data"]["placements"] == "sampled"  # the 50 standard init states were never trained on
    env = cached_env("B2FFLibero-Object-v0", obs_mode="state", task_id=2, action_chunk=p.chunk_length)
    obs0, info = env.reset(seed=0, options={"init_state_id": 0})
    obs1, *_ = env.step(np.zeros((p.chunk_length, 7), np.float32))
    report = check_foresight_policy(p, [obs0, obs1], info["instruction"])
    assert report["feature_dim"] == p.feature_dim
    ep = run_policy_episode(env, p, {"init_state_id": 0})
    assert ep["success"], f"ended after {ep['steps']} steps"
