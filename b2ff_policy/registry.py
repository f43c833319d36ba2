"""Lookup by name for the registries (rules, triggers, policies): an unknown name raises with the closest match.

Rules and triggers that need the run's policy or suite (the learned selector, a calibrated trigger)
implement ``Binds``: ``make_rule(name, policy=..., suite=...)`` calls their ``bind`` once, when the run
creates them; nothing reaches them through globals or guessed paths.
"""

from __future__ import annotations

import difflib
import inspect
from collections.abc import Iterable
from typing import Any, Protocol, runtime_checkable


@runtime_checkable
class Binds(Protocol):
    """A rule or trigger that needs the run's policy and suite: ``bind`` is called once, at creation."""

    def bind(self, *, policy: Any, suite: str | None) -> None: ...


def bind(obj: Any, policy: Any = None, suite: str | None = None) -> Any:
    """``obj.bind(policy=, suite=)`` if ``obj`` is ``Binds`` and a policy is given; returns ``obj``."""
    if policy is not None and isinstance(obj, Binds):
        obj.bind(policy=policy, suite=suite)
    return obj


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


def factory_options(table: dict[str, Any], name: str, **available: Any) -> dict[str, Any]:
    """The run options that ``table[name]``'s factory takes, among ``available`` (None values left out):
    the harness passes each rule or trigger only what it declares."""
    params = inspect.signature(table[name]).parameters if name in table else {}
    return {k: v for k, v in available.items() if k in params and v is not None}
