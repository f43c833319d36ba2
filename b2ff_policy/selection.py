"""The selection-rule protocol (paper Algorithm 1, App. F): what a rule sees when recovery starts
(``RecoveryContext``: o_f, H_f, C_f) and what it decides (``Selection``). Below ``rules`` and the learned
selector's rule, which both implement it."""

from __future__ import annotations

import dataclasses
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from b2ff_policy.bank import Candidate
from b2ff_policy.protocol import ForesightPolicy, Milestone, Observation, encode_many


@dataclasses.dataclass
class RecoveryContext:
    """What a rule may look at when recovery starts at chunk index f."""

    policy: ForesightPolicy
    f: int  # recovery entry index (decision chunks, 1-based)
    obs: Observation  # o_f
    history: list[Observation]  # H_f: the last observations at decision points (oldest first, o_f last)
    candidates: list[Candidate]  # C_f
    rng: np.random.Generator  # seeded per episode

    def encodings(self) -> NDArray[np.float32]:
        """(|C_f|, D) frozen features of the candidates (App. C.1)."""
        return encode_many(self.policy, [c.milestone for c in self.candidates])


@dataclasses.dataclass
class Selection:
    """A rule's decision: ``milestone`` held for the window (None: stay nominal, i.e. no recovery);
    ``candidate`` its position in C_f (None when not from the bank); ``scores`` per candidate if any."""

    milestone: Milestone | None
    candidate: int | None = None
    scores: list[float] | None = None
    abstained: bool = False  # b2ff-abstain chose no-fix from C_f + {no-fix} (milestone None: stay nominal)


class SelectionRule(Protocol):
    """Chooses the recovery visual condition. ``chunk_milestone`` may vary it per recovery chunk."""

    name: str
    uses_bank: bool
    holds_selection: bool  # chunk_milestone is the selected milestone for every chunk (paper rules)

    def select(self, ctx: RecoveryContext) -> Selection: ...

    def chunk_milestone(self, sel: Selection, k: int, obs: Observation, ctx: RecoveryContext) -> Milestone:
        """The milestone for recovery chunk k (0-based) of the window: v* for every paper rule."""
        ...
