"""``B2FFLibero-<Suite>-Recover-v0``: recovery as an RL problem. Every episode starts at a failure's recovery
entry (App. B.1) under a frozen base policy, from the recovery-entry cache, so an RL budget is spent where
recovery happens; the agent adds one residual per chunk to the base policy's chunk.

    import gymnasium as gym, b2ff_gym
    env = gym.make("B2FFLibero-Object-Recover-v0", base_policy="reference", split="train", residual_scale=0.2)
    obs, info = env.reset(seed=0, options={"type": "object_xy"})      # or {"instance": "object-train-012"}
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

- ``reset(seed, options)``: a failure instance of ``split`` drawn uniformly (``options`` may fix ``instance``,
  ``type``, ``bin`` and the noise ``draw``), at its recovery entry: the env's state, o_f and the step index are
  the harness's (``harness.recovery_entry``), bit for bit. An instance whose failure was not injected under the
  base policy (its episode ended first) is listed in ``uninjected`` and not drawn again.
- **Observation** (``residual.residual_obs``): the env's ``state`` and ``object_state``, the base policy's
  chunk for this decision point (L x 7) and, for a foresight base, its milestone's payload.
- **Action**: a residual r in [-1, 1]^4 (x, y, z, gripper), times ``residual_scale``, added to every step of the
  base chunk (``residual.apply_residual``). A zero residual is the base's ``no-fix`` continuation, bit for bit.
- **Reward**: 1 on success (sparse), plus with ``shaping`` > 0 the potential-based term
  ``shaping * (gamma * Phi(s') - Phi(s))``, Phi(s) = -min(|encode(o) - encode(v)|, 10) with v the base's
  milestone at o (a foresight base; off by default). Ng et al. 1999: it leaves the optimal policy unchanged.
- The episode ends at success (terminated) or at the instance's remaining horizon (truncated); the last
  ``info["row"]`` holds the board row's fields (``harness.recovery_row``, rule ``residual``). Each step's
  ``info["budget_sim_steps"]``: the sim steps it ran, plus, on an episode's first step, its prefix's the first
  time this env met that (instance, draw) (what collecting the entry cost, cached or not).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from b2ff_gym.instances import failure_of, load_instances
from b2ff_policy.harness import EvalConfig, RecoveryEntry, instance_options, recovery_entry, recovery_row
from b2ff_policy.leaderboard.config import ENTRY_CACHE
from b2ff_policy.policies import make_policy
from b2ff_policy.protocol import capabilities, env_kwargs, is_foresight
from b2ff_policy.rl.residual import DEFAULT_SCALE, RESIDUAL_DIM, apply_residual, residual_obs
from b2ff_policy.rollout import Episode, chunk_problem, start_episode

ROW_RULE = "residual"  # the rows' rule name
PHI_CAP = 10.0  # the shaping potential's distance cap (encode units)


class RecoverEnv(gym.Env):
    """Episodes from recovery entries of one suite's failure instances, under a frozen base policy."""

    metadata = {"render_modes": []}

    def __init__(
        self,
        suite: str = "Object",
        base_policy: str = "reference",
        split: str = "train",
        residual_scale: float = DEFAULT_SCALE,
        shaping: float = 0.0,
        gamma: float = 0.99,
        physics: str = "exact",
        entry_cache: str | None = ENTRY_CACHE,
        draws: tuple[int, ...] = (0,),
        task_cache: int = 2,
        instances: list[dict[str, Any]] | None = None,
        env: Any = None,
        policy: Any = None,
    ) -> None:
        """``instances``: the failure instances to draw from (default: the split's recoverable ones);
        ``draws``: the noise draws a reset may start in (draw 0: noise-free); ``task_cache``: task models the new
        env keeps (resets switch tasks often); ``env`` / ``policy``: a ready
        env and base policy instead of a new ``B2FFLiberoEnv`` and ``make_policy(base_policy, suite)`` (tests)."""
        if not residual_scale > 0:
            raise ValueError(f"residual_scale must be > 0, got {residual_scale}")
        if shaping < 0 or not 0 < gamma <= 1:
            raise ValueError(f"shaping must be >= 0 and gamma in (0, 1], got {shaping}, {gamma}")
        self.suite, self.split, self.scale, self.shaping, self.gamma = suite, split, residual_scale, shaping, gamma
        self.policy = policy if policy is not None else make_policy(base_policy, suite)
        if not capabilities(self.policy).deterministic:
            raise ValueError(f"{base_policy!r} is not declared deterministic: recovery entries need a branched run")
        if env is None:
            from b2ff_gym.env import B2FFLiberoEnv

            env = B2FFLiberoEnv(suite, inject=True, physics=physics, task_cache=task_cache, **env_kwargs(self.policy))
        self.env = env
        self.config = EvalConfig(rules=("no-fix",), entry_cache=entry_cache, physics=physics)
        pool = instances if instances is not None else load_instances(suite, split)
        self.instances = [i for i in pool if i.get("recoverable", True)]
        if not self.instances:
            raise ValueError(f"no recoverable instances of {suite} {split}")
        self.draws = tuple(int(j) for j in draws)
        self.uninjected: list[str] = []  # instances whose failure the base policy never met
        self._prefixes: set[tuple[str, int]] = set()  # (instance, draw) prefixes already counted in the budget
        self._pending = 0  # a new prefix's sim steps, counted in the next step's ``budget_sim_steps``
        self.foresight = is_foresight(self.policy)
        self.action_space = spaces.Box(-1.0, 1.0, (RESIDUAL_DIM,), np.float32)
        dim = self._obs_dim()
        self.observation_space = spaces.Box(-np.inf, np.inf, (dim,), np.float32)
        self._entry: RecoveryEntry | None = None

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        draw = int(options.pop("draw", self.draws[int(self.np_random.integers(len(self.draws)))]))
        fixed = options.pop("instance", None)
        want = {k: options.pop(k) for k in ("type", "bin") if k in options}
        if options:
            raise ValueError(f"unknown reset options {sorted(options)}: instance, type, bin, draw")
        while True:
            inst = self._pick(fixed, want)
            entry = recovery_entry(self.env, self.policy, inst, self.config, draw)
            if entry is not None and (entry.info.get("failure") or {}).get("injected", True):
                break
            self.uninjected.append(inst["id"])
            if fixed is not None:
                raise ValueError(f"instance {fixed}: the base policy's episode ended before its failure (not injected)")
        self._entry, self._inst, self._draw = entry, inst, draw
        self._obs, self._info = entry.obs, entry.info
        self._chunks, self._start = 0, int(entry.info.get("episode_sim_steps", 0))
        if (inst["id"], draw) not in self._prefixes:  # what the prefix cost, run here or read from the cache
            self._prefixes.add((inst["id"], draw))
            self._pending = self._start
        self._next = self._base_chunk()
        info = {"instance": inst["id"], "draw": draw, "recovery_entry": entry.info.get("recovery_entry")}
        info["step"] = self._start
        return self._observation(), info

    def step(self, action: Any):
        assert self._entry is not None, "reset first"
        r = np.clip(np.asarray(action, np.float32).reshape(RESIDUAL_DIM), -1.0, 1.0)
        base, m = self._next
        problem = chunk_problem(base, self.policy.chunk_length)
        if problem:  # the base policy's own chunk is invalid: the episode ends as the harness's would
            return self._end(False, f"policy returned an invalid chunk: {problem}", 0.0)
        phi0 = self._phi(m)
        chunk = apply_residual(base, r, self.scale)
        if self._entry.noise is not None:
            chunk = self._entry.noise(chunk, self._info)
        before = int(self._info.get("episode_sim_steps", 0))
        obs, _, term, trunc, info = self.env.step(chunk)
        self._entry.wrapper.executed(chunk, obs, info)
        spent, self._pending = self._pending + int(info.get("episode_sim_steps", 0)) - before, 0
        self._obs, self._info = obs, info
        self._chunks += 1
        if term or trunc:
            out = self._end(bool(term), None, -phi0 * self.shaping if self.shaping else 0.0, truncated=not term)
            out[-1]["budget_sim_steps"] = spent
            return out
        self._next = self._base_chunk()
        shaped = self.shaping * (self.gamma * self._phi(self._next[1]) - phi0) if self.shaping else 0.0
        step = int(info.get("episode_sim_steps", 0))
        return self._observation(), float(shaped), False, False, {"step": step, "budget_sim_steps": spent}

    # ------------------------------------------------------------------ internals
    def _pick(self, fixed: str | None, want: dict[str, Any]) -> dict[str, Any]:
        if fixed is not None:
            hit = [i for i in self.instances if i["id"] == fixed]
            if not hit:
                raise ValueError(f"instance {fixed!r} is not a recoverable {self.suite} {self.split} instance")
            return hit[0]
        pool = [
            i
            for i in self.instances
            if i["id"] not in self.uninjected
            and ("type" not in want or failure_of(i)[0] == want["type"])
            and ("bin" not in want or failure_of(i)[1] == want["bin"])
        ]
        if not pool:
            left = f"no {self.suite} {self.split} instance left with {want or 'any failure'}"
            raise ValueError(f"{left} ({len(self.uninjected)} uninjected under the base policy)")
        return pool[int(self.np_random.integers(len(pool)))]

    def _base_chunk(self) -> tuple[np.ndarray, Any]:
        """The base policy's chunk at this decision point (through the no-fix wrapper, as the harness runs
        it) and the milestone it was made for (a second ``predict``: a deterministic policy gives the same)."""
        a = self._entry.wrapper.step(self._obs, self._info)  # type: ignore[union-attr]
        m = self.policy.predict(self._obs)[0] if self.foresight else None
        return np.asarray(a), m

    def _observation(self) -> np.ndarray:
        return residual_obs(self._obs, self._next[0], self._next[1])

    def _phi(self, milestone: Any) -> float:
        if not self.shaping or milestone is None:
            return 0.0
        d = np.linalg.norm(np.asarray(self.policy.encode(self._obs)) - np.asarray(self.policy.encode(milestone)))
        return -float(min(d, PHI_CAP))

    def _end(self, success: bool, error: str | None, shaped: float, truncated: bool = False):
        steps = int(self._info.get("episode_sim_steps", 0)) - self._start
        ep = Episode(self._obs, self._info, True, success and error is None, error, self._chunks, steps)
        w = self._entry.wrapper  # type: ignore[union-attr]
        row = recovery_row(self._inst, ROW_RULE, self.config.seed, ep, w, self._draw)
        reward = float(ep.success) + shaped
        self._entry = None
        # the last observation carries the last chunk executed (no decision follows)
        return self._observation(), reward, error is not None or not truncated, truncated, {"row": row}

    def _obs_dim(self) -> int:
        """The observation's length, from a plain reset of the first instance (no injection is run)."""
        inst = self.instances[0]
        obs, _ = start_episode(self.env, self.policy, instance_options(inst), seed=0)
        m, a = self.policy.predict(obs)
        return int(residual_obs(obs, np.asarray(a), m if self.foresight else None).shape[0])
