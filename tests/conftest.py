"""Shared real-MuJoCo envs: building a LIBERO model costs 2-5 s, so tests reuse them."""

from __future__ import annotations

import gymnasium as gym
import pytest

import b2ff_gym  # noqa: F401  (registers the ids)

_CACHE: dict[tuple, gym.Env] = {}


def make_cached(env_id: str, **kwargs) -> gym.Env:
    """One env per (id, kwargs) for the whole session; closed at the end."""
    key = (env_id, tuple(sorted(kwargs.items())))
    if key not in _CACHE:
        _CACHE[key] = gym.make(env_id, disable_env_checker=True, **kwargs)
    return _CACHE[key]


@pytest.fixture(scope="session")
def cached_env():
    yield make_cached
    for env in _CACHE.values():
        env.close()
    _CACHE.clear()
