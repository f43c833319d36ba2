"""Lockstep check of :mod:`b2ff_gym.fast_step` against LIBERO's own step.

Two ``B2FFLiberoEnv`` of one suite, one with ``fast_step=False`` (LIBERO's step) and one with the fast
path, are reset with the same options and given the same actions; after every ``step`` (and every
``reset`` / ``restore``) the observations, rewards, flags, ``info``, the full MuJoCo integration state
(``mjSTATE_INTEGRATION``: qpos, qvel, act, warm start, ctrl, applied forces, mocap, time), the sensor
data and the env snapshot (controller, robot buffers, observable timers) must be bitwise equal. Used by
``tests/b2ff_gym/test_fast_step.py`` (a CI sample) and ``benchmarks/fast_step_identity.py`` (at scale).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import mujoco
import numpy as np

from b2ff_gym.env import B2FFLiberoEnv

_STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION


@dataclasses.dataclass(frozen=True)
class Episode:
    """One lockstep episode: reset options, an action source and optional snapshot/restore branch."""

    options: dict[str, Any]  # reset options (task_id, init_state_id, failure / instance ...)
    actions: str = "random"  # "random" (seeded Gaussian, random gripper) or "expert" (scripted expert)
    steps: int = 30  # env steps (chunks when the envs are chunked)
    seed: int = 0  # reset seed and random-action seed
    branch_at: int | None = None  # snapshot here, finish, restore, then replay with other random actions


def tree_diff(a: Any, b: Any, path: str = "") -> str | None:
    """Where two nested dicts / lists / arrays / scalars first differ bitwise (dtype included), or None."""
    if isinstance(a, dict):
        if not isinstance(b, dict) or a.keys() != b.keys():
            return f"{path}: keys {sorted(a)} vs {sorted(b) if isinstance(b, dict) else type(b)}"
        for k in a:
            d = tree_diff(a[k], b[k], f"{path}.{k}")
            if d:
                return d
        return None
    if isinstance(a, (list, tuple)):
        if not isinstance(b, (list, tuple)) or len(a) != len(b):
            return f"{path}: length differs"
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            d = tree_diff(x, y, f"{path}[{i}]")
            if d:
                return d
        return None
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a2, b2 = np.asarray(a), np.asarray(b)
        if a2.dtype != b2.dtype or a2.shape != b2.shape or a2.tobytes() != b2.tobytes():
            return f"{path}: arrays differ ({a2.dtype}{a2.shape} vs {b2.dtype}{b2.shape})"
        return None
    if isinstance(a, float) and isinstance(b, float):
        return None if np.float64(a).tobytes() == np.float64(b).tobytes() else f"{path}: {a!r} vs {b!r}"
    if type(a) is not type(b):
        return f"{path}: {type(a).__name__} vs {type(b).__name__}"
    if hasattr(a, "__dict__") and not dataclasses.is_dataclass(a):  # e.g. robosuite's ring buffers
        return tree_diff(vars(a), vars(b), path)
    return None if a == b else f"{path}: {a!r} vs {b!r}"


def sim_fingerprint(env: B2FFLiberoEnv) -> dict[str, Any]:
    """Everything a future of ``env`` depends on, as plain arrays: MuJoCo state, sensors, snapshot."""
    raw = env.raw_env.env
    model, data = raw.sim.model._model, raw.sim.data._data
    state = np.empty(mujoco.mj_stateSize(model, _STATE_SPEC))
    mujoco.mj_getState(model, data, state, _STATE_SPEC)
    snap = env.snapshot()
    return {
        "mj_state": state,
        "sensordata": data.sensordata.copy(),
        "snapshot": {k: v for k, v in dataclasses.asdict(snap).items() if k not in ("mj_state", "extra")},
        "episode": snap.extra["episode"],
    }


class Lockstep:
    """A reference env (LIBERO's step) and a fast env, driven together; ``run`` returns a report."""

    def __init__(self, suite: str, **env_kwargs: Any) -> None:
        self.ref = B2FFLiberoEnv(suite, fast_step=False, **env_kwargs)
        self.fast = B2FFLiberoEnv(suite, fast_step=True, **env_kwargs)
        self.compared = 0  # comparisons made (steps + resets + restores)
        self.done, self.last_info = False, {}

    def close(self) -> None:
        self.ref.close()
        self.fast.close()

    def _check(self, what: str, out_ref: Any, out_fast: Any) -> None:
        d = tree_diff(out_ref, out_fast, what)
        if d is None:
            d = tree_diff(sim_fingerprint(self.ref), sim_fingerprint(self.fast), f"{what} sim")
        self.compared += 1
        if d is not None:
            raise AssertionError(f"fast step differs from LIBERO's: {d}")

    def _actions(self, rng: np.random.Generator) -> np.ndarray:
        a = np.clip(rng.normal(0.0, 0.5, self.ref.action_space.shape), -1.0, 1.0)
        a[..., 6] = np.where(rng.random(a[..., 6].shape) < 0.5, -1.0, 1.0)
        return a.astype(np.float32)

    def _play(self, rng: np.random.Generator, steps: int, experts: tuple | None) -> int:
        n = 0
        for _ in range(steps):
            if self.done:
                break
            if experts is not None:
                a_ref, a_fast = experts[0].act(), experts[1].act()
                if a_ref.tobytes() != a_fast.tobytes():
                    raise AssertionError("fast step differs from LIBERO's: expert actions differ")
            else:
                a_ref = a_fast = self._actions(rng)
            out_ref, out_fast = self.ref.step(a_ref), self.fast.step(a_fast)
            self._check(f"step {n}", out_ref, out_fast)
            self.done = out_ref[2] or out_ref[3]
            self.last_info = out_ref[4]
            n += 1
        return n

    def run(self, ep: Episode) -> dict[str, Any]:
        """Play one episode in lockstep; raises ``AssertionError`` naming the first difference."""
        from b2ff_gym.expert import ScriptedExpert

        if ep.actions not in ("random", "expert"):
            raise ValueError(f"actions {ep.actions!r} is not one of random, expert")
        if ep.actions == "expert" and self.ref.action_chunk is not None:
            raise ValueError("the scripted expert gives single actions: use envs without action_chunk")
        out_ref = self.ref.reset(seed=ep.seed, options=ep.options)
        self._check("reset", out_ref, self.fast.reset(seed=ep.seed, options=ep.options))
        self.last_info, self.done = out_ref[1], False
        experts = (ScriptedExpert(self.ref), ScriptedExpert(self.fast)) if ep.actions == "expert" else None
        rng = np.random.default_rng(ep.seed)
        branched = False
        if ep.branch_at is None:
            n = self._play(rng, ep.steps, experts)
        else:
            n = self._play(rng, ep.branch_at, experts)
            if not self.done:  # an episode over before branch_at has nothing to branch from
                snaps = self.ref.snapshot(), self.fast.snapshot()
                n += self._play(rng, ep.steps - ep.branch_at, experts)
                self._check("restore", self.ref.restore(snaps[0]), self.fast.restore(snaps[1]))
                self.done, branched = False, True
                # the branch: other (random) actions from the restored state
                n += self._play(np.random.default_rng(ep.seed + 1), ep.steps - ep.branch_at, None)
        info = self.last_info
        return {"steps": n, "branched": branched, "success": bool(info["is_success"]), "failure": info.get("failure")}
