"""The ``reference`` entry of the policy registry (``b2ff_policy.policies.POLICIES``), named there as
``module:factory`` text so that the registry does not import the policy that imports it."""

from __future__ import annotations

from pathlib import Path

from b2ff_policy.protocol import ForesightPolicy
from b2ff_policy.reference.policy import ReferencePolicy, shipped_checkpoint


def make_reference(suite: str, checkpoint: str | Path | None = None, lookahead: int = 1) -> ForesightPolicy:
    """The CPU reference policy: ``checkpoint`` (default: the suite's shipped one); ``lookahead`` S > 1: its
    action head aims S chunks ahead along the familiar future (``lookahead.py``; the checkpoint must have
    been trained with ``--hindsight-k`` >= S)."""
    path = checkpoint if checkpoint is not None else shipped_checkpoint(suite)
    if lookahead == 1:
        return ReferencePolicy.load(path)
    from b2ff_policy.reference.lookahead import LookaheadPolicy

    return LookaheadPolicy.load(path, lookahead)
