"""Recovery-mode entry: TriggerIndex of Algorithm 1 (paper App. B).

A trigger looks at each decision point and returns the chunk-level recovery index f, or None. The
controlled trigger reads ``info["recovery_entry"]`` that the ``-Inject-`` env sets when the failure is
applied (App. B.1); the delayed one fires k env steps later (the trigger-timing ablation, App. G.2).
An online detector implements the same two methods.
"""

from __future__ import annotations

from typing import Any, Protocol

from b2ff_policy.protocol import Observation
from b2ff_policy.registry import bind, create


class Trigger(Protocol):
    """``reset()`` per episode; ``index(t, obs, info)`` at decision chunk t (1-based) -> f or None."""

    name: str

    def reset(self) -> None: ...

    def index(self, t: int, obs: Observation, info: dict[str, Any]) -> int | None: ...


class ControlledTrigger:
    """f = the injected failure's chunk index, reported by the env (``info["recovery_entry"]``)."""

    name = "controlled"

    def reset(self) -> None:
        pass

    def index(self, t: int, obs: Observation, info: dict[str, Any]) -> int | None:
        f = info.get("recovery_entry")
        return int(f) if f is not None else None


class DelayedTrigger:
    """Fires ``delay_steps`` env steps after the injection: at the first decision point at or past it,
    with f = that point's chunk index."""

    name = "delayed"

    def __init__(self, delay_steps: int = 10) -> None:
        if delay_steps < 0:
            raise ValueError(f"delay_steps must be >= 0, got {delay_steps}")
        self.delay_steps = delay_steps

    def reset(self) -> None:
        pass

    def index(self, t: int, obs: Observation, info: dict[str, Any]) -> int | None:
        fail = info.get("failure") or {}
        if not fail.get("injected") or fail.get("sim_step") is None:
            return None
        if int(info.get("episode_sim_steps", 0)) < int(fail["sim_step"]) + self.delay_steps:
            return None
        return max(1, t - 1)  # the chunk just executed (k = 0 gives the controlled trigger's f)


TRIGGERS: dict[str, Any] = {"controlled": ControlledTrigger, "delayed": DelayedTrigger}


def make_trigger(name: str, *, policy: Any = None, suite: str | None = None, **kwargs: Any) -> Trigger:
    """A registered trigger by name (``TRIGGERS``); unknown names raise with the closest match. A trigger
    that needs the run's policy or suite (``registry.Binds``, e.g. a calibrated one) is bound here."""
    return bind(create("trigger", TRIGGERS, name, **kwargs), policy, suite)
