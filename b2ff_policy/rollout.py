"""Run a foresight policy's nominal (joint-mode) rollout on a B2FF LIBERO env."""

from __future__ import annotations

from typing import Any

import numpy as np

from b2ff_policy.protocol import ForesightPolicy


def run_policy_episode(env: Any, policy: ForesightPolicy, options: dict[str, Any], *, seed: int = 0) -> dict[str, Any]:
    """Reset ``env`` (made with ``action_chunk=policy.chunk_length``) with ``options`` and execute one
    joint-mode chunk per decision point until the episode ends (paper Eq. (1), nominal mode)."""
    if getattr(env.unwrapped, "action_chunk", None) != policy.chunk_length:
        raise ValueError(
            f"env runs chunks of {getattr(env.unwrapped, 'action_chunk', None)} steps; the policy's are "
            f"{policy.chunk_length}: make the env with action_chunk={policy.chunk_length}"
        )
    obs, info = env.reset(seed=seed, options=options)
    policy.reset(info["instruction"], seed=seed)
    term = trunc = False
    chunks = 0
    while not (term or trunc):
        _, a = policy.predict(obs)
        if a.shape != (policy.chunk_length, 7) or not np.all(np.isfinite(a)):
            bad = f"bad action chunk: shape {a.shape}, finite {bool(np.all(np.isfinite(a)))}"
            return {"success": False, "chunks": chunks, "steps": info["episode_sim_steps"], "error": bad, "info": info}
        obs, _, term, trunc, info = env.step(a)
        chunks += 1
    return {"success": bool(term), "chunks": chunks, "steps": info["episode_sim_steps"], "error": None, "info": info}
