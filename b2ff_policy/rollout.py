"""Run a policy's nominal (joint-mode) rollout on a B2FF LIBERO env; the chunk-length check every runner shares."""

from __future__ import annotations

from typing import Any

import numpy as np

from b2ff_policy.protocol import ForesightPolicy, NominalPolicy, Policy, TaskInfo


def check_chunk_length(env: Any, policy: Any) -> None:
    """A clear error when ``env`` (a chunked B2FF env, possibly gym-wrapped) runs chunks of another
    length than ``policy.chunk_length``; envs that do not say their chunk length are not checked."""
    have = getattr(getattr(env, "unwrapped", env), "action_chunk", None)
    want = policy.chunk_length
    if have is not None and have != want:
        raise ValueError(
            f"env runs chunks of {have} steps; the policy's are {want}: make the env with action_chunk={want}"
        )
    if have is None and hasattr(getattr(env, "unwrapped", env), "action_chunk"):
        raise ValueError(f"env takes single actions (action_chunk=None); the policy emits chunks of {want}")


def bad_chunk(a: Any, length: int) -> str | None:
    """Why ``a`` is not an (L, 7) finite array, or None."""
    if not isinstance(a, np.ndarray) or a.shape != (length, 7) or not np.all(np.isfinite(a)):
        shape = getattr(a, "shape", type(a).__name__)
        finite = bool(np.all(np.isfinite(a))) if isinstance(a, np.ndarray) else False
        return f"policy returned an invalid chunk (shape {shape}, finite {finite})"
    return None


def run_policy_episode(
    env: Any, policy: ForesightPolicy | Policy, options: dict[str, Any], *, seed: int = 0
) -> dict[str, Any]:
    """Reset ``env`` (made with ``action_chunk=policy.chunk_length``) with ``options`` and run one episode:
    a ``ForesightPolicy`` in its nominal mode (one joint-mode chunk per decision point, paper Eq. (1)),
    or any ``Policy`` (e.g. a ``RecoveryWrapper``) by its ``step``."""
    check_chunk_length(env, policy)
    runner: Policy = NominalPolicy(policy) if isinstance(policy, ForesightPolicy) else policy
    obs, info = env.reset(seed=seed, options=options)
    suite = getattr(getattr(getattr(env, "unwrapped", env), "suite", None), "name", None)
    runner.reset(info["instruction"], seed=seed, task=TaskInfo.from_info(info, suite=suite))
    term = trunc = False
    chunks = 0
    while not (term or trunc):
        a = runner.step(obs, info)
        bad = bad_chunk(a, policy.chunk_length)
        if bad:
            return {"success": False, "chunks": chunks, "steps": info["episode_sim_steps"], "error": bad, "info": info}
        obs, _, term, trunc, info = env.step(a)
        chunks += 1
    return {"success": bool(term), "chunks": chunks, "steps": info["episode_sim_steps"], "error": None, "info": info}
