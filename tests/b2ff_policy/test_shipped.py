"""The shipped reference-policy checkpoints: each loads, conforms, and solves an easy real held-out episode."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("torch")

from b2ff_policy.checker import check_foresight_policy  # noqa: E402
from b2ff_policy.reference.policy import CHECKPOINTS, ReferencePolicy  # noqa: E402
from b2ff_policy.rollout import run_policy_episode  # noqa: E402

# One easy (suite -> task id) per shipped checkpoint, solved at init state 0 in benchmarks/policy_success.py.
EASY_TASK = {"Object": 2, "Spatial": 3, "Goal": 6, "Long": 6}
SHIPPED = sorted(p.name for p in CHECKPOINTS.iterdir() if (p / "config.json").exists())


def test_every_shipped_checkpoint_has_an_easy_task_here():
    assert "Object" in SHIPPED
    assert set(SHIPPED) <= set(EASY_TASK), f"add an easy task for {sorted(set(SHIPPED) - set(EASY_TASK))}"


@pytest.mark.parametrize("suite", SHIPPED)
def test_shipped_checkpoint_conforms_and_solves_a_held_out_episode(suite):
    """Trained on sampled placements only (+ takeovers from them), so init state 0 is held out; deterministic
    rollout. The env is closed after the test, not cached: one per suite would hold GBs for the session."""
    import gymnasium as gym

    p = ReferencePolicy.load(CHECKPOINTS / suite)
    # the 50 standard init states were never trained on: scripted demos and expert takeovers both start
    # from freshly sampled placements
    assert set(p.meta["data"]["placements"].split("+")) <= {"sampled", "takeover"}, p.meta["data"]
    assert "sampled" in p.meta["data"]["placements"]
    assert p.meta["suite"] == suite
    env = gym.make(
        f"B2FFLibero-{suite}-v0",
        disable_env_checker=True,
        obs_mode="state",
        task_id=EASY_TASK[suite],
        action_chunk=p.chunk_length,
    )
    try:
        obs0, info = env.reset(seed=0, options={"init_state_id": 0})
        obs1, *_ = env.step(np.zeros((p.chunk_length, 7), np.float32))
        report = check_foresight_policy(p, [obs0, obs1], info["instruction"])
        assert report["feature_dim"] == p.feature_dim
        ep = run_policy_episode(env, p, {"init_state_id": 0})
    finally:
        env.close()
    assert ep["success"], f"{suite} task {EASY_TASK[suite]} ended after {ep['steps']} steps"


@pytest.mark.parametrize("suite", SHIPPED)
def test_padded_and_exact_object_state_give_the_same_features(suite):
    """An env made without task_id pads object_state to the suite layout (slots, then joints); every
    task of every shipped checkpoint reads it, including a task with all the slots but fewer joints."""
    p = ReferencePolicy.load(CHECKPOINTS / suite)
    rng = np.random.default_rng(0)
    ns, nj = p.spec.n_slots, p.spec.n_joints
    for t, instruction in enumerate(p.instructions):
        p.reset(instruction)
        n_obj, n_j = p.task_counts[t]
        exact = rng.normal(size=7 * n_obj + n_j).astype(np.float32)
        padded = np.zeros(7 * ns + nj, np.float32)
        padded[: 7 * n_obj], padded[7 * ns : 7 * ns + n_j] = exact[: 7 * n_obj], exact[7 * n_obj :]
        state = rng.normal(size=16).astype(np.float32)
        f_exact = p.features({"state": state, "object_state": exact})
        np.testing.assert_array_equal(f_exact, p.features({"state": state, "object_state": padded}))
