"""The one episode loop on the fake env: hooks called in order, chunk validation in one place (shape,
finite, range), pause/resume and cut, per-action stepping equal to chunked stepping."""

from __future__ import annotations

import re

import numpy as np
import pytest
from fake_policies import DeterministicFake, FakeInjectEnv

from b2ff_policy.protocol import NominalPolicy
from b2ff_policy.rollout import (
    EpisodeHooks,
    check_chunk_length,
    chunk_problem,
    run_episode,
    run_policy_episode,
    start_episode,
)


class Recorder(EpisodeHooks):
    def __init__(self, pause_at: int | None = None, cut_at: int | None = None):
        self.log: list[tuple[str, int]] = []
        self.pause_at, self.cut_at = pause_at, cut_at

    def pause(self, obs, info):
        self.log.append(("pause", info["episode_sim_steps"]))
        return info["episode_sim_steps"] == self.pause_at

    def on_chunk(self, chunk, obs, info):
        self.log.append(("chunk", info["episode_sim_steps"]))
        return info["episode_sim_steps"] == self.cut_at

    def on_step(self, obs, info):
        self.log.append(("step", info["episode_sim_steps"]))

    def on_decision(self, obs, info):
        self.log.append(("decision", info["episode_sim_steps"]))


class PerActionEnv(FakeInjectEnv):
    """The fake env stepped one action at a time (``action_chunk=None``)."""

    def __init__(self, **kw):
        super().__init__(**kw)
        self.action_chunk = None

    def step(self, a):
        assert a.shape == (7,)
        return super().step(a[None])


class Scripted:
    """Returns the given chunks in turn (then the last one again)."""

    chunk_length = 5

    def __init__(self, *chunks):
        self.chunks, self.k = list(chunks), 0

    def reset(self, instruction, *, seed=None, task=None):
        self.k = 0

    def step(self, obs, info=None):
        a = self.chunks[min(self.k, len(self.chunks) - 1)]
        self.k += 1
        return a


GOOD = np.full((5, 7), 1.0, np.float32)  # the bounds themselves are valid


def _start(env, policy):
    return start_episode(env, policy, {}, seed=0)


def test_hooks_are_called_in_order_at_every_decision_point():
    env, pol = FakeInjectEnv(goal=0.8), NominalPolicy(DeterministicFake())
    hooks = Recorder()
    ep = run_episode(env, pol, *_start(env, pol), hooks=hooks)
    assert ep.ended and not ep.success and ep.error is None and ep.chunks == 20  # truncated at the horizon
    names = [n for n, _ in hooks.log]
    assert names == ["pause", "chunk", "step", "decision"] * ep.chunks  # no pause after the last chunk
    steps = [t for n, t in hooks.log if n == "decision"]
    assert steps == [5 * (k + 1) for k in range(ep.chunks)] and ep.new_sim_steps == ep.sim_steps == steps[-1]


def test_per_action_stepping_gives_the_chunked_episode():
    pol = NominalPolicy(DeterministicFake())
    chunked = run_policy_episode(FakeInjectEnv(goal=0.8), DeterministicFake(), {})
    env = PerActionEnv(goal=0.8)
    check_chunk_length(env, pol, per_action=True)
    hooks = Recorder()
    ep = run_episode(env, pol, *_start(env, pol), hooks=hooks, per_action=True)
    assert (ep.success, ep.chunks) == (chunked["success"], chunked["chunks"])
    assert ep.sim_steps == chunked["steps"]
    n_steps = sum(n == "step" for n, _ in hooks.log)
    assert n_steps == ep.sim_steps  # one on_step per action
    with pytest.raises(ValueError, match="action_chunk=None"):
        check_chunk_length(FakeInjectEnv(), pol, per_action=True)
    with pytest.raises(ValueError, match="single actions"):
        check_chunk_length(env, pol)


@pytest.mark.parametrize(
    ("chunk", "why"),
    [
        (np.zeros((4, 7), np.float32), "got shape"),
        (np.zeros((5, 6), np.float32), "got shape"),
        (np.where(np.eye(5, 7) > 0, np.nan, 0).astype(np.float32), "non-finite"),
        (np.full((5, 7), np.inf, np.float32), "non-finite"),
        (np.full((5, 7), 1.5, np.float32), "outside \\[-1, 1\\]"),
        ([[0.0] * 7] * 5, "numpy array"),
    ],
)
def test_an_invalid_chunk_ends_the_episode_with_its_reason_before_the_env_runs_it(chunk, why):
    env = FakeInjectEnv()
    pol = Scripted(GOOD, chunk)
    hooks = Recorder()
    ep = run_episode(env, pol, *_start(env, pol), hooks=hooks)
    assert ep.ended and not ep.success and ep.chunks == 1 and ep.sim_steps == 5  # the good chunk ran only
    assert ep.error.startswith("policy returned an invalid chunk") and re.search(why, ep.error)
    assert [n for n, _ in hooks.log].count("chunk") == 1  # on_chunk never sees the invalid chunk
    assert chunk_problem(GOOD, 5) is None and chunk_problem(-GOOD, 5) is None


def test_pause_then_resume_is_one_episode_and_cut_stops_before_the_env():
    env, pol = FakeInjectEnv(goal=0.8), NominalPolicy(DeterministicFake())  # truncated at 100 steps
    full = run_episode(env, pol, *_start(env, pol))
    obs, info = _start(env, pol)
    first = run_episode(env, pol, obs, info, hooks=Recorder(pause_at=10))
    assert first.paused and not first.ended and first.sim_steps == 10 and first.new_sim_steps == 10
    rest = run_episode(env, pol, first.obs, first.info)
    assert rest.success == full.success and rest.sim_steps == full.sim_steps
    assert first.new_sim_steps + rest.new_sim_steps == full.new_sim_steps
    obs, info = _start(env, pol)
    cut = run_episode(env, pol, obs, info, hooks=Recorder(cut_at=5))
    assert cut.cut and not cut.ended and cut.sim_steps == 5 and cut.chunks == 1  # the second chunk never ran
