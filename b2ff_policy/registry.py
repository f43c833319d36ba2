"""Lookup by name for the registries (rules, triggers): an unknown name raises with the closest match."""

from __future__ import annotations

import difflib
from typing import Any


def create(kind: str, table: dict[str, Any], name: str, **kwargs: Any) -> Any:
    """``table[name](**kwargs)``; ``kind`` names the registry in the error ("selection rule", "trigger")."""
    if name not in table:
        close = difflib.get_close_matches(name, list(table), n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ValueError(f"unknown {kind} {name!r}{hint}; known: {', '.join(table)}")
    return table[name](**kwargs)
