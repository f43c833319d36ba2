"""Episode runners for (policy, rule) pairs on failure-injected instances (paper Sec. 4.1 protocol).

``run_recovery_episode`` drives a ``RecoveryWrapper`` on an ``-Inject-`` env through one committed
instance and returns a JSON-ready record; a policy that returns a wrong shape or NaN fails that episode
with the reason recorded instead of crashing the run.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from b2ff_policy.recovery import RecoveryWrapper


def run_recovery_episode(env: Any, wrapper: RecoveryWrapper, instance: dict[str, Any], *, seed: int = 0) -> dict:
    """One instance, start to end; ``env`` made with ``inject=True, action_chunk=L``."""
    t0 = time.perf_counter()
    opts = {"instance": {k: instance[k] for k in ("suite", "task_id", "init_state_id", "failure")}}
    obs, info = env.reset(seed=seed, options=opts)
    wrapper.reset(info["instruction"], seed=seed)
    term = trunc = False
    error = None
    L = wrapper.chunk_length
    while not (term or trunc):
        a = wrapper.step(obs, info)
        if not isinstance(a, np.ndarray) or a.shape != (L, 7) or not np.all(np.isfinite(a)):
            shape = getattr(a, "shape", type(a).__name__)
            error = f"policy returned an invalid chunk (shape {shape}, finite {bool(np.all(np.isfinite(a)))})"
            break
        obs, _, term, trunc, info = env.step(a)
    rec = wrapper.record
    fail = info.get("failure") or {}
    return {
        "instance": instance["id"],
        "suite": instance["suite"],
        "task_id": instance["task_id"],
        "type": instance["failure"]["type"],
        "bin": instance["failure"]["bin"],
        "rule": wrapper.rule.name,
        "seed": seed,
        "success": bool(term) and error is None,
        "injected": bool(fail.get("injected")),
        "sim_steps": int(info.get("episode_sim_steps", 0)),
        "f": rec.f,
        "chosen_offset": rec.chosen_offset,
        "candidate_indices": rec.recoveries[0]["candidate_indices"] if rec.recoveries else None,
        "modes": "".join("j" if m == "joint" else "a" for m in rec.modes),
        "bank_seconds": round(rec.bank_seconds, 4),
        "seconds": round(time.perf_counter() - t0, 3),
        "error": error,
    }
