"""Shared real-MuJoCo envs: building a LIBERO model costs 2-5 s, so tests reuse them."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import b2ff_gym  # noqa: F401  (registers the ids)

_CACHE: dict[tuple[str, str], gym.Env] = {}


def make_cached(env_id: str, **kwargs) -> gym.Env:
    """One env per (id, kwargs) for the whole session; closed at the end."""
    key = (env_id, repr(sorted(kwargs.items())))
    if key not in _CACHE:
        _CACHE[key] = gym.make(env_id, disable_env_checker=True, **kwargs)
    return _CACHE[key]


@pytest.fixture(scope="session")
def cached_env():
    yield make_cached
    for env in _CACHE.values():
        env.close()
    _CACHE.clear()


def _tree_equal(a, b) -> bool:
    """Bitwise equality of nested dicts / lists / arrays (dtype included)."""
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_tree_equal(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_tree_equal(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and np.array_equal(a, b)
    return a == b


@pytest.fixture(scope="session")
def tree_equal():
    return _tree_equal
