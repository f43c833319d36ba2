"""The shipped reference-policy checkpoints: each loads, conforms, and solves an easy real held-out episode."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("torch")

from b2ff_policy.checker import check_foresight_policy  # noqa: E402
from b2ff_policy.reference.policy import CHECKPOINTS, ReferencePolicy  # noqa: E402
from b2ff_policy.rollout import run_policy_episode  # noqa: E402

# One easy (suite -> task id) per shipped checkpoint, solved at init state 0 in benchmarks/policy_success.py.
EASY_TASK = {"Object": 2, "Spatial": 3, "Goal": 6, "Long": 5}
SHIPPED = sorted(p.name for p in CHECKPOINTS.iterdir() if (p / "config.json").exists())


def test_every_shipped_checkpoint_has_an_easy_task_here():
    assert "Object" in SHIPPED
    assert set(SHIPPED) <= set(EASY_TASK), f"add an easy task for {sorted(set(SHIPPED) - set(EASY_TASK))}"


@pytest.mark.parametrize("suite", SHIPPED)
def test_shipped_checkpoint_conforms_and_solves_a_held_out_episode(cached_env, suite):
    """Trained on sampled placements only, so init state 0 is held out; deterministic rollout."""
    p = ReferencePolicy.load(CHECKPOINTS / suite)
    assert p.meta["data"]["placements"] == "sampled"  # the 50 standard init states were never trained on
    assert p.meta["suite"] == suite
    env = cached_env(f"B2FFLibero-{suite}-v0", obs_mode="state", task_id=EASY_TASK[suite], action_chunk=p.chunk_length)
    obs0, info = env.reset(seed=0, options={"init_state_id": 0})
    obs1, *_ = env.step(np.zeros((p.chunk_length, 7), np.float32))
    report = check_foresight_policy(p, [obs0, obs1], info["instruction"])
    assert report["feature_dim"] == p.feature_dim
    ep = run_policy_episode(env, p, {"init_state_id": 0})
    assert ep["success"], f"{suite} task {EASY_TASK[suite]} ended after {ep['steps']} steps"
