"""Foresight policies by spec: a registry, ``module:factory`` targets and the ``b2ff.policies`` entry points.

A *policy spec* is one string, the same on every command that takes ``--policy``:

    SPEC    = TARGET [ "," KEY "=" VALUE ]...
    TARGET  = a registered name      reference                        (``POLICIES``)
            | an entry point name    my-vla                           (group ``b2ff.policies``)
            | module:factory         my_pkg.policies:make_vla
    VALUE   = JSON (1, 0.5, true, null, "text"), else the plain text; ``{suite}`` is replaced by the suite

    reference                                         each suite's shipped checkpoint
    reference,checkpoint=runs/policy/{suite}          your own checkpoints, one per suite
    b2ff_policy.examples.image_policy:make_policy,blur=2

The factory is called once per suite as ``factory(suite="Goal", **kwargs)`` and returns a
``ForesightPolicy``; so one spec gives a policy per suite of a multi-suite leaderboard. An installed
package adds a policy without editing this project:

    [project.entry-points."b2ff.policies"]
    my-vla = "my_pkg.policies:make_vla"

Every row a policy produces carries ``fingerprint(policy)``: the policy's own ``fingerprint()`` if it
declares one (the reference policy: its weights, config and code), else a hash of its class's source.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import inspect
import json
from importlib import metadata
from pathlib import Path
from typing import Any

from b2ff_gym.suites import get_suite
from b2ff_policy.checker import missing_members
from b2ff_policy.protocol import ActionPolicy, Fingerprinted, ForesightPolicy
from b2ff_policy.registry import unknown_name_error

ENTRY_POINT_GROUP = "b2ff.policies"
DEFAULT_POLICY = "reference"


# name -> factory, or its "module:factory" (imported when used: the reference policy imports this module)
POLICIES: dict[str, Any] = {
    "reference": "b2ff_policy.reference.factory:make_reference",
    # a foresight policy behind `b2ff serve` (or any server speaking its protocol): remote,uri=ws://host:8000
    "remote": "b2ff_policy.remote.client:make_remote",
    # any openpi policy server, actions only (no-fix on the -Inject- envs): openpi,uri=ws://host:8000
    "openpi": "b2ff_policy.remote.openpi:make_openpi",
    # the toy image-reading foresight VLA of README "Bring your own VLA" (numpy only; solves nothing)
    "image-example": "b2ff_policy.examples.image_policy:make_policy",
    # a base policy plus an RL residual once recovery starts (b2ff train-residual): residual,checkpoint=DIR;
    # the controls residual,base=reference,kind=zero | kind=random
    "residual": "b2ff_policy.rl.residual:make_residual",
}


@dataclasses.dataclass(frozen=True)
class PolicySpec:
    """A parsed policy spec (``PolicySpec.parse("reference,checkpoint=runs/policy/{suite}")``)."""

    target: str
    kwargs: tuple[tuple[str, Any], ...] = ()

    @classmethod
    def parse(cls, text: str) -> PolicySpec:
        text = text.strip()
        if not text:
            raise ValueError("empty policy spec: give a name (reference), an entry point or module:factory")
        target, *parts = [p.strip() for p in text.split(",")]
        kwargs: list[tuple[str, Any]] = []
        for part in parts:
            key, eq, value = part.partition("=")
            if not eq or not key.strip().isidentifier():
                raise ValueError(f"policy spec {text!r}: {part!r} is not KEY=VALUE (a Python name, '=', a value)")
            kwargs.append((key.strip(), _value(value.strip())))
        keys = [k for k, _ in kwargs]
        if len(set(keys)) != len(keys):
            raise ValueError(f"policy spec {text!r} repeats a keyword")
        return cls(target, tuple(kwargs))

    def __str__(self) -> str:
        return ",".join([self.target, *(f"{k}={v if isinstance(v, str) else json.dumps(v)}" for k, v in self.kwargs)])

    def kwargs_for(self, suite: str) -> dict[str, Any]:
        return {k: v.replace("{suite}", suite) if isinstance(v, str) else v for k, v in self.kwargs}

    def label(self, suite: str) -> str:
        """The policy's name in rows and reports: the spec with ``{suite}`` filled in."""
        return str(self).replace("{suite}", suite)


def _value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def _entry_points() -> dict[str, Any]:
    return {ep.name: ep for ep in metadata.entry_points(group=ENTRY_POINT_GROUP)}


def resolve_factory(target: str) -> Any:
    """The factory of a spec's target: registered name, then entry point, then ``module:factory``."""
    if target in POLICIES:
        found = POLICIES[target]
        return resolve_factory(found) if isinstance(found, str) else found
    eps = _entry_points()
    if target in eps:
        return eps[target].load()
    if ":" in target:
        module, _, attr = target.partition(":")
        try:
            obj: Any = importlib.import_module(module)
        except ImportError as err:
            raise ValueError(f"policy {target!r}: cannot import module {module!r} ({err})") from err
        for name in attr.split("."):
            if not hasattr(obj, name):
                raise ValueError(f"policy {target!r}: module {module!r} has no {attr!r}")
            obj = getattr(obj, name)
        if not callable(obj):
            raise ValueError(f"policy {target!r} is not callable")
        return obj
    raise unknown_name_error(
        "policy", target, [*POLICIES, *eps], extra="; or give module:factory (e.g. my_pkg.policies:make_vla)"
    )


def make_policy(spec: str | PolicySpec = DEFAULT_POLICY, suite: str = "Goal", **kwargs: Any) -> ForesightPolicy:
    """The policy of ``spec`` for ``suite`` (``make_policy("reference", "Goal", checkpoint=...)``);
    ``kwargs`` add to (and override) the spec's keywords. A factory may return an actions-only policy
    (``protocol.ActionPolicy``) that says so with ``actions_only = True``: it runs ``no-fix`` only."""
    spec = spec if isinstance(spec, PolicySpec) else PolicySpec.parse(spec)
    suite = get_suite(suite).name
    factory = resolve_factory(spec.target)
    kw = {**spec.kwargs_for(suite), **kwargs}
    try:
        inspect.signature(factory).bind(suite=suite, **kw)
    except TypeError as err:
        raise TypeError(f"policy {spec.target!r} does not take these arguments (suite={suite!r}, {kw}): {err}") from err
    except ValueError:  # no signature to inspect (a builtin): let the call say
        pass
    policy = factory(suite=suite, **kw)
    if getattr(policy, "actions_only", False) and isinstance(policy, ActionPolicy):
        return policy  # type: ignore[return-value]
    if not isinstance(policy, ForesightPolicy):
        raise TypeError(
            f"policy {spec.target!r} returned a {type(policy).__name__}, which lacks ForesightPolicy members: "
            + ", ".join(missing_members(policy))
            + " (an actions-only policy declares actions_only = True: it runs no-fix only)"
        )
    return policy


def fingerprint(policy: Any) -> dict[str, Any]:
    """Which version of a policy: its own ``fingerprint()`` if declared, else its class and a hash of
    the source file that defines it. Always has ``"sha"`` (16 hex digits over the whole fingerprint)."""
    if isinstance(policy, Fingerprinted):
        fp = dict(policy.fingerprint())
    else:
        cls = type(policy)
        fp = {"class": f"{cls.__module__}.{cls.__qualname__}", "code": source_hash(cls)}
    fp.pop("sha", None)
    fp["sha"] = hashlib.sha256(json.dumps(fp, sort_keys=True, default=str).encode()).hexdigest()[:16]
    return fp


def source_hash(obj: Any) -> str:
    """16 hex digits of the SHA-256 of the source file defining ``obj`` ("unknown" if it has none)."""
    try:
        path = inspect.getsourcefile(obj)
    except TypeError:
        path = None
    if not path or not Path(path).exists():
        return "unknown"
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]
