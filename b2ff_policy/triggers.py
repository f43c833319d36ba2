"""Recovery-mode entry: TriggerIndex of Algorithm 1 (paper App. B).

A trigger looks at each decision point and returns the chunk-level recovery index f, or None. The
controlled trigger reads ``info["recovery_entry"]`` that the ``-Inject-`` env sets when the failure is
applied (App. B.1); the delayed one fires k env steps later (the trigger-timing ablation, App. G.2).
The online trigger (App. B.2, ``b2ff_policy/online``) estimates f from proprioceptive history: it
declares ``ObservesExecution`` (the wrapper shows it each executed chunk) and ``Forks`` (a copy of its
state per shared-prefix branch); the controlled and delayed triggers need neither.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

from b2ff_policy.online.trigger import OnlineTrigger
from b2ff_policy.protocol import ActionChunk, Observation
from b2ff_policy.registry import bind, create, factory_options


class Trigger(Protocol):
    """``reset()`` per episode; ``index(t, obs, info)`` at decision chunk t (1-based) -> f or None."""

    name: str

    def reset(self) -> None: ...

    def index(self, t: int, obs: Observation, info: dict[str, Any]) -> int | None: ...


@runtime_checkable
class ObservesExecution(Protocol):
    """A trigger that reads what was executed: ``observe(t, chunk, obs, info)`` says chunk t (1-based, the
    one the env ran, after any draw's action noise) led to ``obs`` / ``info``; ``observe(0, None, obs, info)``
    gives the episode's first observation. The wrapper calls it before ``index(t + 1, ...)``; ``index``
    stays a pure function of what was observed: asked twice at one decision point, it answers the same."""

    def observe(self, t: int, chunk: ActionChunk | None, obs: Observation, info: dict[str, Any]) -> None: ...


@runtime_checkable
class Forks(Protocol):
    """A stateful trigger's copy for a branch (shared-prefix branching): the branch goes on from the same
    history without touching the original's."""

    def fork(self) -> Trigger: ...


@runtime_checkable
class ReportsValues(Protocol):
    """A trigger whose per-chunk metric values go into the episode's row (``trigger_values``), so its
    thresholds can be swept offline from one run (the detector's ROC)."""

    def values(self) -> list[dict[str, Any]]: ...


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


TRIGGERS: dict[str, Any] = {"controlled": ControlledTrigger, "delayed": DelayedTrigger, "online": OnlineTrigger}


CONTROLLED = "controlled"


def rule_label(rule: str, trigger: str) -> str:
    """A board row's rule under ``trigger``: the rule itself under the controlled trigger, else
    ``rule@trigger`` (``b2ff@online``), so the rows of both triggers sit side by side in one board."""
    return rule if trigger == CONTROLLED else f"{rule}@{trigger}"


def parse_rule_label(label: str) -> tuple[str, str]:
    """(rule, trigger) of a board row's rule label (``rule_label``'s inverse)."""
    rule, _, trigger = label.partition("@")
    return rule, trigger or CONTROLLED


def trigger_options(name: str, **available: Any) -> dict[str, Any]:
    """The run options (e.g. ``calibration``) that trigger ``name`` takes, among ``available`` (None values
    left out): the harness passes each trigger only what it declares."""
    return factory_options(TRIGGERS, name, **available)


def make_trigger(name: str, *, policy: Any = None, suite: str | None = None, **kwargs: Any) -> Trigger:
    """A registered trigger by name (``TRIGGERS``); unknown names raise with the closest match. A trigger
    that needs the run's policy or suite (``registry.Binds``, e.g. a calibrated one) is bound here."""
    return bind(create("trigger", TRIGGERS, name, **kwargs), policy, suite)
