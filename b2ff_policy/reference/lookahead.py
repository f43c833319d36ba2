"""``reference,lookahead=S``: the reference policy with its action head aiming S chunks ahead along the
familiar future (issue "Raise the ceiling where it is low": milestones further ahead than one chunk).

A milestone stays the predicted features one chunk ahead, so the bank, the candidate offsets and every rule
are unchanged. What changes is how a subgoal becomes actions: for a subgoal v (the policy's own prediction,
or a held milestone in recovery mode, Algorithm 1) the action head is given

    g = imagine^{S-1}(v)       the familiar future S - 1 chunks beyond v (v itself for S = 1)

so a held milestone pulls the arm toward where the familiar trajectory goes after it, not only to the point
one chunk past the anchor. The action head must have been trained on goals that far ahead
(``b2ff train-policy --hindsight-k K`` with K >= S): a checkpoint that never saw them is refused. Nothing
is trained from the bank or recovery rollouts; S is an inference-time setting of a given checkpoint.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from b2ff_policy.protocol import ActionChunk, Milestone
from b2ff_policy.reference.policy import ReferencePolicy


class LookaheadPolicy(ReferencePolicy):
    """A ``ReferencePolicy`` whose subgoals are rolled S - 1 chunks further before the action head."""

    def __init__(self, net: Any, meta: dict[str, Any], path: Path | None = None, lookahead: int = 2) -> None:
        super().__init__(net, meta, path)
        trained = int(meta.get("train", {}).get("hindsight_k", 1))
        if not 1 <= lookahead <= trained:
            where = path or "this checkpoint"
            raise ValueError(
                f"lookahead={lookahead}: {where} was trained on action-head goals 1..{trained} chunks ahead "
                f"(train-policy --hindsight-k {trained}); use lookahead in 1..{trained}, or train with "
                f"--hindsight-k {max(lookahead, 1)}"
            )
        self.lookahead = lookahead

    @classmethod
    def load(cls, path: str | Path, lookahead: int = 2) -> LookaheadPolicy:  # type: ignore[override]
        base = ReferencePolicy.load(path)
        return cls(base.net, base.meta, base.path, lookahead)

    def fingerprint(self) -> dict[str, Any]:
        from b2ff_policy.policies import source_hash

        fp = super().fingerprint()
        return fp | {"lookahead": self.lookahead, "code": fp["code"] + source_hash(LookaheadPolicy)}

    def act(self, obs: dict[str, NDArray[Any]], milestone: Milestone) -> ActionChunk:
        return self._act(self.features(obs), self.ahead(np.asarray(milestone.payload, np.float32)))

    def predict(self, obs: dict[str, NDArray[Any]]) -> tuple[Milestone, ActionChunk]:
        x = self.features(obs)
        v = self.imagine(Milestone(payload=x)).payload
        return Milestone(payload=v), self._act(x, self.ahead(v))

    def ahead(self, v: NDArray[np.float32]) -> NDArray[np.float32]:
        """imagine^{S-1}(v): the action head's goal for subgoal v."""
        m = Milestone(payload=v)
        for _ in range(self.lookahead - 1):
            m = self.imagine(m)
        return np.asarray(m.payload, np.float32)
