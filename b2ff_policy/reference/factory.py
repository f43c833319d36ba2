"""The ``reference`` entry of the policy registry (``b2ff_policy.policies.POLICIES``), named there as
``module:factory`` text so that the registry does not import the policy that imports it."""

from __future__ import annotations

import json
from pathlib import Path

from b2ff_policy.protocol import ForesightPolicy
from b2ff_policy.reference.lookahead import LookaheadPolicy
from b2ff_policy.reference.policy import ReferencePolicy, shipped_checkpoint


def make_reference(suite: str, checkpoint: str | Path | None = None, lookahead: int = 1) -> ForesightPolicy:
    """The CPU reference policy: ``checkpoint`` (default: the suite's shipped one); ``lookahead`` S > 1: its
    action head aims S chunks ahead along the familiar future (``lookahead.py``; the checkpoint must have
    been trained with ``--hindsight-k`` >= S)."""
    path = checkpoint if checkpoint is not None else shipped_checkpoint(suite)
    meta_file = Path(path) / "config.json"
    if meta_file.exists() and json.loads(meta_file.read_text()).get("model", {}).get("action_features") == "task":
        from b2ff_policy.reference.task_centric import TaskCentricPolicy  # torch at its top

        if lookahead != 1:
            raise ValueError(f"{path} is a task-centric checkpoint (task_centric.py): lookahead is not supported")
        return TaskCentricPolicy.load(path)
    if lookahead == 1:
        return ReferencePolicy.load(path)

    return LookaheadPolicy.load(path, lookahead)
