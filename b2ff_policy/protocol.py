"""The foresight-policy protocol that B2FF wraps (paper Sec. 3, Eq. (1); App. A.1; App. C.1).

A *foresight-driven* policy generates a future subgoal ``v`` (a milestone) and an action chunk
``a`` of ``L`` steps, and can also generate actions with the subgoal clamped to a given milestone:

    predict(o)      ~ pi(v, a | I, o)            joint subgoal-action generation (nominal execution)
    act(o, v*)      ~ pi(a | I, o; v <- v*)      action-only generation with a fixed subgoal (recovery)
    imagine(v)      ~ pi(v | I, v_prev)          the future marginal; the familiar-future bank is
                                                 v_m = imagine(v_{m-1}) from v_0 = milestone_from_obs(o_0)
    encode(x)       z(x) in R^D                   the frozen feature space (the paper's proxy-VQ
                                                 features) for observations and milestones alike

Any VLA (UD-VLA, a diffusion policy with a visual-foresight head, our CPU reference policy)
implements these few methods; ``b2ff_policy.checker.check_foresight_policy`` verifies an
implementation the way Gymnasium's env checker verifies an env.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

ActionChunk = NDArray[np.float32]
"""(L, 7) float32 in the env's action convention (LIBERO OSC delta pose + gripper, in [-1, 1])."""

Observation = Any
"""What the env returns (a dict of arrays for B2FF LIBERO envs); each policy says which keys it reads."""


@dataclasses.dataclass(frozen=True, eq=False)
class Milestone:
    """A future subgoal ``v`` (paper Eq. (1)): a policy-specific payload, cheap to store.

    ``payload`` is whatever the policy conditions on (UD-VLA: future-image tokens; the reference
    policy: a predicted low-dim state). ``images`` are optional renderings for display only (the bank
    filmstrip); nothing in B2FF reads them for decisions. ``index`` is the bank index m of an imagined
    milestone (None for milestones predicted online).
    """

    payload: NDArray[Any]
    images: dict[str, NDArray[np.uint8]] | None = None
    index: int | None = None

    @property
    def nbytes(self) -> int:
        """Storage of the payload (the paper's 12-milestone UD-VLA bank is 68 KiB)."""
        return int(np.asarray(self.payload).nbytes)

    def equals(self, other: Milestone) -> bool:
        """Same payload, bitwise (dtype and shape included)."""
        a, b = np.asarray(self.payload), np.asarray(other.payload)
        return a.dtype == b.dtype and a.shape == b.shape and bool(np.array_equal(a, b))


@runtime_checkable
class ForesightPolicy(Protocol):
    """A frozen foresight-driven policy with the two inference modes of paper Eq. (1).

    Attributes:
        chunk_length: L, env steps per action chunk (one decision point per chunk).
        feature_dim: D of ``encode``.

    Optional: ``deterministic = True`` declares that no call changes the policy's later outputs (no
    sampling state), so the harness may branch every rule from one shared nominal prefix
    (``b2ff_policy.harness``); without it each rule runs its own episode.
    """

    chunk_length: int
    feature_dim: int

    def reset(self, instruction: str, *, seed: int | None = None) -> None:
        """Start an episode for ``instruction``; ``seed`` makes every later call reproducible."""
        ...

    def predict(self, obs: Observation) -> tuple[Milestone, ActionChunk]:
        """Joint mode pi(v, a | I, o): the next subgoal and the (L, 7) float32 chunk toward it."""
        ...

    def act(self, obs: Observation, milestone: Milestone) -> ActionChunk:
        """Action-only mode pi(a | I, o; v <- milestone): the (L, 7) float32 chunk toward ``milestone``."""
        ...

    def imagine(self, milestone: Milestone) -> Milestone:
        """The future marginal pi(v | I, v_prev): the milestone one chunk after ``milestone``."""
        ...

    def milestone_from_obs(self, obs: Observation) -> Milestone:
        """v_0 = o_0: the observation as a milestone, where the bank's imagination starts (App. A.1)."""
        ...

    def encode(self, x: Observation | Milestone) -> NDArray[np.float32]:
        """(D,) float32 frozen features of an observation or a milestone, in one space (App. C.1)."""
        ...
