"""Conformance checker for foresight policies (like ``gymnasium.utils.env_checker.check_env``).

    from b2ff_policy.checker import check_foresight_policy
    check_foresight_policy(my_vla, observations=[obs0, obs1], instruction="put the bowl on the plate")

It calls every method of ``b2ff_policy.protocol.ForesightPolicy`` and raises ``PolicyCheckError``
naming the first violation: shapes and dtypes, finite values, determinism under a seed, that the
action-only mode really depends on the clamped milestone (else recovery cannot steer anything), and
that ``imagine`` chains into a bank of same-shaped milestones.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from b2ff_policy.protocol import ForesightPolicy, Milestone, Observation
from b2ff_policy.rollout import chunk_problem


class PolicyCheckError(AssertionError):
    """A foresight policy violates the protocol; the message says which method and how."""


MEMBERS = ("chunk_length", "feature_dim", "reset", "predict", "act", "imagine", "milestone_from_obs", "encode")


def missing_members(policy: Any) -> list[str]:
    """The ``ForesightPolicy`` members ``policy`` lacks."""
    return [m for m in MEMBERS if not hasattr(policy, m)]


def _positive_int(name: str, v: Any) -> int:
    """A positive integer of any integer type (``np.int64`` included); a clear error otherwise."""
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)):
        raise PolicyCheckError(f"{name} must be a positive int, got {v!r} of type {type(v).__name__}")
    if v <= 0:
        raise PolicyCheckError(f"{name} must be positive, got {v}")
    return int(v)


def _same_obs(a: Any, b: Any) -> bool:
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same_obs(a[k], b[k]) for k in a)
    try:
        return bool(np.array_equal(np.asarray(a), np.asarray(b)))
    except (TypeError, ValueError):
        return a is b


def _float_leaves(p: Any, where: str = "payload") -> list[tuple[str, np.ndarray]]:
    """The numeric arrays of a payload (an array, or a dict of arrays), with their names."""
    if isinstance(p, dict):
        return [leaf for k, v in p.items() for leaf in _float_leaves(v, f"{where}[{k!r}]")]
    return [(where, np.asarray(p))]


def _show(leaves: list[tuple[str, Any, tuple[int, ...]]]) -> str:
    return ", ".join(f"{w} {d}{list(shape)}" for w, d, shape in leaves)


def _chunk_ok(name: str, a: Any, length: int) -> np.ndarray:
    problem = chunk_problem(a, length)  # the episode loop's own validation (b2ff_policy.rollout)
    if problem:
        raise PolicyCheckError(f"{name} {problem}")
    if a.dtype != np.float32:
        raise PolicyCheckError(f"{name} must return float32 actions, got {a.dtype}")
    return a


def _milestone_ok(name: str, m: Any, like: Milestone | None = None) -> Milestone:
    if not isinstance(m, Milestone):
        raise PolicyCheckError(f"{name} must return a b2ff_policy.protocol.Milestone, got {type(m).__name__}")
    leaves = _float_leaves(m.payload)
    for where, p in leaves:
        if p.dtype.kind in "fc" and not np.all(np.isfinite(p)):
            raise PolicyCheckError(f"{name} returned a milestone with non-finite {where}")
    if like is not None:
        want = [(w, q.dtype, q.shape) for w, q in _float_leaves(like.payload)]
        got = [(w, p.dtype, p.shape) for w, p in leaves]
        if got != want:
            raise PolicyCheckError(f"{name} returned {_show(got)}, but milestones so far are {_show(want)}")
    return m


def _features_ok(name: str, z: Any, dim: int) -> np.ndarray:
    if not isinstance(z, np.ndarray) or z.dtype != np.float32 or z.shape != (dim,):
        got = f"{z.dtype}{list(z.shape)}" if isinstance(z, np.ndarray) else type(z).__name__
        raise PolicyCheckError(f"{name} must return (feature_dim,) = ({dim},) float32 features, got {got}")
    if not np.all(np.isfinite(z)):
        raise PolicyCheckError(f"{name} returned non-finite features")
    return z


def check_foresight_policy(
    policy: ForesightPolicy,
    observations: Sequence[Observation],
    instruction: str,
    *,
    seed: int = 0,
    bank_size: int = 4,
) -> dict[str, Any]:
    """Check ``policy`` against the protocol on at least two distinct ``observations`` of one task.

    Returns a small report (chunk length, feature dim, milestone bytes) when every check passes.
    """
    if len(observations) < 2:
        raise ValueError("check_foresight_policy needs at least two observations (to test that act depends on v)")
    if not isinstance(policy, ForesightPolicy):
        missing = ", ".join(missing_members(policy))
        raise PolicyCheckError(f"{type(policy).__name__} lacks ForesightPolicy members: {missing}")
    length, dim = _positive_int("chunk_length", policy.chunk_length), _positive_int("feature_dim", policy.feature_dim)
    o0, o1 = observations[0], observations[1]
    if _same_obs(o0, o1):
        raise ValueError(
            "check_foresight_policy needs two *different* observations (to test that act depends on v); "
            "observations[0] and observations[1] are identical"
        )

    def episode() -> list[Any]:
        policy.reset(instruction, seed=seed)
        v0 = _milestone_ok("milestone_from_obs", policy.milestone_from_obs(o0))
        v, a = policy.predict(o0)
        v = _milestone_ok("predict", v)
        a = _chunk_ok("predict", a, length)
        bank = [v0]
        for _ in range(bank_size):
            bank.append(_milestone_ok("imagine", policy.imagine(bank[-1]), like=bank[1] if len(bank) > 1 else None))
        a_fixed = [_chunk_ok("act", policy.act(o1, m), length) for m in bank[1:]]
        z = [_features_ok("encode(obs)", policy.encode(o), dim) for o in (o0, o1)]
        z += [_features_ok("encode(milestone)", policy.encode(m), dim) for m in bank]
        return [v, a, bank, a_fixed, z]

    first, second = episode(), episode()
    # determinism: the same seed gives the same outputs, call for call
    v1, a1, bank1, af1, z1 = first
    v2, a2, bank2, af2, z2 = second
    if not v1.equals(v2) or not np.array_equal(a1, a2):
        raise PolicyCheckError("predict is not deterministic: reset(instruction, seed) twice gave different outputs")
    if not all(m.equals(n) for m, n in zip(bank1, bank2, strict=True)):
        raise PolicyCheckError("imagine is not deterministic under reset(seed): two banks differ")
    if not all(np.array_equal(x, y) for x, y in zip(af1, af2, strict=True)):
        raise PolicyCheckError("act is not deterministic under reset(seed)")
    if not all(np.array_equal(x, y) for x, y in zip(z1, z2, strict=True)):
        raise PolicyCheckError("encode is not deterministic")
    # imagine must move: a bank of identical milestones has nothing to select from
    if all(bank1[1].equals(m) for m in bank1[2:]):
        raise PolicyCheckError("imagine returns the same milestone again and again (the bank does not progress)")
    # act must depend on the clamped milestone, or recovery-time selection changes nothing
    if all(np.allclose(af1[0], x, atol=1e-6) for x in af1[1:]):
        raise PolicyCheckError("act(obs, milestone) gives the same chunk for every milestone of the bank")
    return {
        "chunk_length": length,
        "feature_dim": dim,
        "milestone_bytes": bank1[1].nbytes,
        "bank_bytes": sum(m.nbytes for m in bank1[1:]),
    }
