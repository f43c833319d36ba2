"""The one episode loop: any ``Policy`` on a B2FF LIBERO env, one action chunk per decision point
(paper Eq. (1) for a policy in its nominal mode, Algorithm 1 for a ``RecoveryWrapper``).

Nominal rollouts, the evaluation harness (its shared prefix and every branch), qualitative videos,
expert takeovers and label collection all run ``run_episode``; what differs between them is in
``EpisodeHooks``: where to pause (a trigger about to fire, a step budget), what to do with a chunk
before it runs (a branch that is already known), what to record after each env step (frames) or
decision point (snapshots). A chunk is validated here, and only here (``chunk_problem``): a policy
that returns a wrong shape, NaN/inf or actions outside [-1, 1] ends its episode as a failure with the
reason recorded, and the run goes on.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np

from b2ff_policy.protocol import (
    ForesightPolicy,
    NominalPolicy,
    Observation,
    Policy,
    ReportsExecution,
    TaskInfo,
    reset_policy,
)

ACTION_DIM = 7  # delta EEF pose (6) + gripper (1), LIBERO's OSC action


def chunk_problem(a: Any, length: int) -> str | None:
    """Why ``a`` is not a valid ``(length, 7)`` action chunk (an array, finite, within [-1, 1]), or None."""
    if not isinstance(a, np.ndarray):
        return f"must return a numpy array, got {type(a).__name__}"
    if a.shape != (length, ACTION_DIM):
        return f"must return an (L, 7) = ({length}, 7) chunk, got shape {a.shape}"
    if not np.all(np.isfinite(a)):
        return "returned non-finite actions"
    if np.any(np.abs(a) > 1.0 + 1e-6):
        return f"returned actions outside [-1, 1] (max |a| = {np.abs(a).max():.3g})"
    return None


def check_chunk_length(env: Any, policy: Any, *, per_action: bool = False) -> None:
    """A clear error when ``env`` (a B2FF env, possibly gym-wrapped) does not run ``policy``'s chunks:
    chunks of another length, or single actions (``action_chunk=None``) unless stepped ``per_action``.
    Envs that do not say their chunk length are not checked."""
    have = getattr(getattr(env, "unwrapped", env), "action_chunk", None)
    want = policy.chunk_length
    if per_action:
        if have is not None:
            raise ValueError(f"env runs chunks of {have} steps: make it with action_chunk=None to step per action")
        return
    if have is not None and have != want:
        raise ValueError(
            f"env runs chunks of {have} steps; the policy's are {want}: make the env with action_chunk={want}"
        )
    if have is None and hasattr(getattr(env, "unwrapped", env), "action_chunk"):
        raise ValueError(f"env takes single actions (action_chunk=None); the policy emits chunks of {want}")


class EpisodeHooks:
    """What a caller adds to ``run_episode``; every method is optional (the defaults do nothing).

    Call order per decision point: ``pause`` → policy ``step`` → (chunk validated) → ``on_chunk`` →
    env step(s), each followed by ``on_step`` → the policy's ``executed`` (``ReportsExecution``) →
    ``on_decision``.
    """

    def pause(self, obs: Observation, info: dict[str, Any]) -> bool:
        """True: stop before this decision point (the episode is not over; e.g. a trigger about to fire)."""
        return False

    def on_chunk(self, chunk: np.ndarray, obs: Observation, info: dict[str, Any]) -> bool:
        """A valid chunk the policy returned, before the env runs it; True: stop here (``cut``)."""
        return False

    def on_step(self, obs: Observation, info: dict[str, Any]) -> None:
        """After each env step: once per chunk on a chunked env, once per action with ``per_action``."""

    def on_decision(self, obs: Observation, info: dict[str, Any]) -> None:
        """After the chunk has run (the next decision point's observation, or the episode's last)."""


@dataclasses.dataclass
class Episode:
    """Where ``run_episode`` stopped."""

    obs: Observation
    info: dict[str, Any]
    ended: bool  # terminated or truncated (else paused, cut, or an invalid chunk: see ``error``)
    success: bool  # terminated by task success, with no invalid chunk
    error: str | None  # why the policy's chunk was invalid
    chunks: int  # chunks this call ran
    new_sim_steps: int  # env steps this call ran
    paused: bool = False  # ``hooks.pause`` stopped it
    cut: bool = False  # ``hooks.on_chunk`` stopped it

    @property
    def sim_steps(self) -> int:
        return int(self.info.get("episode_sim_steps", 0))


def run_episode(
    env: Any,
    policy: Policy,
    obs: Observation,
    info: dict[str, Any],
    *,
    hooks: EpisodeHooks | None = None,
    per_action: bool = False,
    noise: Callable[[np.ndarray, dict[str, Any]], np.ndarray] | None = None,
) -> Episode:
    """Step ``policy`` from (obs, info) until the episode ends or a hook stops it.

    ``env`` runs one chunk per ``step`` (made with ``action_chunk=policy.chunk_length``), or, with
    ``per_action``, one action per ``step`` (``action_chunk=None``: e.g. to render every frame); the
    episode's sim steps are read from ``info["episode_sim_steps"]``. ``noise(chunk, info)`` (a
    ``draws.ActionNoise``) gives the chunk the env executes, after the policy's chunk is validated and
    shown to ``hooks.on_chunk``.
    """
    hooks = hooks or EpisodeHooks()
    length = policy.chunk_length
    tell = policy.executed if isinstance(policy, ReportsExecution) else None
    start = int(info.get("episode_sim_steps", 0))
    chunks = 0

    def done(ended: bool, success: bool, error: str | None = None, **kw: bool) -> Episode:
        steps = int(info.get("episode_sim_steps", 0)) - start
        return Episode(obs, info, ended, success and error is None, error, chunks, steps, **kw)

    while True:
        if hooks.pause(obs, info):
            return done(False, False, paused=True)
        a = policy.step(obs, info)
        problem = chunk_problem(a, length)
        if problem:
            return done(True, False, f"policy returned an invalid chunk: {problem}")
        if hooks.on_chunk(a, obs, info):
            return done(False, False, cut=True)
        if noise is not None:
            a = noise(a, info)
        term = trunc = False
        for row in a if per_action else (a,):
            obs, _, term, trunc, info = env.step(row)
            hooks.on_step(obs, info)
            if term or trunc:
                break
        if tell is not None:
            tell(a, obs, info)
        chunks += 1
        hooks.on_decision(obs, info)
        if term or trunc:
            return done(True, bool(term))


def start_episode(
    env: Any,
    policy: Policy,
    options: dict[str, Any],
    *,
    seed: int = 0,
    policy_seed: int | None = None,
    **reset_kw: Any,
) -> tuple[Observation, dict[str, Any]]:
    """``env.reset(seed, options)``, then ``policy.reset`` with the instruction, the seed (``policy_seed``
    where given: a draw of a policy not declared deterministic) and the task's ``TaskInfo`` (where the
    policy accepts it); ``reset_kw`` goes to ``policy.reset`` (e.g. ``rule_seed``)."""
    obs, info = env.reset(seed=seed, options=options)
    seed = seed if policy_seed is None else policy_seed
    suite = options.get("instance", {}).get("suite") or getattr(
        getattr(getattr(env, "unwrapped", env), "suite", None), "name", None
    )
    task = TaskInfo.from_info(info, suite=suite)
    if reset_kw:
        policy.reset(info["instruction"], seed=seed, task=task, **reset_kw)
    else:
        reset_policy(policy, info["instruction"], seed=seed, task=task)
    return obs, info


def as_policy(policy: ForesightPolicy | Policy) -> Policy:
    """A ``ForesightPolicy`` in its nominal mode (``NominalPolicy``); any other ``Policy`` as it is."""
    return NominalPolicy(policy) if isinstance(policy, ForesightPolicy) else policy


def run_policy_episode(
    env: Any, policy: ForesightPolicy | Policy, options: dict[str, Any], *, seed: int = 0
) -> dict[str, Any]:
    """Reset ``env`` (made with ``action_chunk=policy.chunk_length``) with ``options`` and run one episode:
    a ``ForesightPolicy`` in its nominal mode (paper Eq. (1)), or any ``Policy`` (e.g. a
    ``RecoveryWrapper``) by its ``step``."""
    check_chunk_length(env, policy)
    runner = as_policy(policy)
    obs, info = start_episode(env, runner, options, seed=seed)
    ep = run_episode(env, runner, obs, info)
    return {"success": ep.success, "chunks": ep.chunks, "steps": ep.sim_steps, "error": ep.error, "info": ep.info}
