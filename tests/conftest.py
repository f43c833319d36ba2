"""Shared real-MuJoCo envs: building a LIBERO model costs 2-5 s, so tests in one module reuse them.

The cache is per module, not per session: every env holds a MuJoCo model (and some an EGL renderer), and a
session-long cache grew pytest to ~6 GB, enough to make later subprocess-spawning tests (ffmpeg, Ray) fail at fork
with ENOMEM on a tighter CI machine. At each module's end the envs are closed and freed memory is handed back.
"""

from __future__ import annotations

import ctypes
import gc

import gymnasium as gym
import numpy as np
import pytest

import b2ff_gym  # noqa: F401  (registers the ids)

_CACHE: dict[tuple[str, str], gym.Env] = {}


def make_cached(env_id: str, **kwargs) -> gym.Env:
    """One env per (id, kwargs) for the current test module; closed at the module's end."""
    key = (env_id, repr(sorted(kwargs.items())))
    if key not in _CACHE:
        _CACHE[key] = gym.make(env_id, disable_env_checker=True, **kwargs)
    return _CACHE[key]


def release_memory() -> None:
    """Collect garbage and ask glibc to return freed heap pages to the OS (a no-op elsewhere)."""
    gc.collect()
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


@pytest.fixture(scope="module")
def cached_env():
    yield make_cached
    for env in _CACHE.values():
        env.close()
    _CACHE.clear()
    release_memory()


@pytest.fixture(autouse=True, scope="module")
def _release_memory_after_module():
    yield
    release_memory()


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
