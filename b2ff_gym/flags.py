"""Help-text helpers for the frozen config dataclasses that tyro turns into command lines."""

from __future__ import annotations

from typing import Annotated, Any

import tyro


def shown_default(text: str) -> Any:
    """tyro's marker for a field whose default is empty: its help ends "(default: <text>)", not "(default: )"."""
    return tyro.conf.arg(help_behavior_hint=f"(default: {text})")


# a command's suites: empty means every suite the policy has (the reference policy: its shipped checkpoints)
Suites = Annotated[tuple[str, ...], shown_default("the shipped suites for reference, else all four")]
