"""Lookup by name for the registries (rules, triggers, policies): an unknown name raises with the closest match."""

from __future__ import annotations

import difflib
from collections.abc import Iterable
from typing import Any


def unknown_name_error(kind: str, name: str, known: Iterable[str], extra: str = "") -> ValueError:
    """``unknown <kind> 'x' (did you mean 'y'?); known: ...`` (``extra`` is appended)."""
    known = list(known)
    close = difflib.get_close_matches(name, known, n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    return ValueError(f"unknown {kind} {name!r}{hint}; known: {', '.join(known)}{extra}")


def create(kind: str, table: dict[str, Any], name: str, **kwargs: Any) -> Any:
    """``table[name](**kwargs)``; ``kind`` names the registry in the error ("selection rule", "trigger")."""
    if name not in table:
        raise unknown_name_error(kind, name, table)
    return table[name](**kwargs)
