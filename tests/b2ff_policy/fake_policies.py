"""Tiny fake foresight policies (no MuJoCo, no torch): fixtures for protocol / wrapper tests."""

from __future__ import annotations

import numpy as np

from b2ff_policy.protocol import Milestone


class FakeForesightPolicy:
    """Milestones are 4-d "states"; the future marginal drifts them by a fixed step (plus seeded noise);
    actions steer the observed state toward the clamped milestone."""

    chunk_length = 5
    feature_dim = 4

    def __init__(self, noise: float = 0.01) -> None:
        self.noise = noise
        self.rng = np.random.default_rng(0)
        self.step = np.array([0.1, 0.0, -0.05, 0.02], np.float32)

    def reset(self, instruction: str, *, seed: int | None = None) -> None:
        self.rng = np.random.default_rng(seed)

    def _state(self, obs) -> np.ndarray:
        return np.asarray(obs["state"], np.float32)[:4]

    def milestone_from_obs(self, obs) -> Milestone:
        return Milestone(payload=self._state(obs).copy(), index=0)

    def imagine(self, milestone: Milestone) -> Milestone:
        nxt = milestone.payload + self.step + self.rng.normal(0, self.noise, 4).astype(np.float32)
        return Milestone(payload=nxt.astype(np.float32), index=None if milestone.index is None else milestone.index + 1)

    def act(self, obs, milestone: Milestone) -> np.ndarray:
        d = np.clip((milestone.payload - self._state(obs)) * 5.0, -1.0, 1.0)
        a = np.zeros((self.chunk_length, 7), np.float32)
        a[:, :4] = d
        return a

    def predict(self, obs):
        v = self.imagine(self.milestone_from_obs(obs))
        v = Milestone(payload=v.payload)
        return v, self.act(obs, v)

    def encode(self, x) -> np.ndarray:
        p = x.payload if isinstance(x, Milestone) else self._state(x)
        return np.asarray(p, np.float32).copy()


class IgnoresMilestone(FakeForesightPolicy):
    def act(self, obs, milestone):
        return np.zeros((self.chunk_length, 7), np.float32)


class WrongDtype(FakeForesightPolicy):
    def act(self, obs, milestone):
        return super().act(obs, milestone).astype(np.float64)


class Unseeded(FakeForesightPolicy):
    def reset(self, instruction, *, seed=None):
        self.rng = np.random.default_rng()  # ignores the seed


class StuckBank(FakeForesightPolicy):
    def imagine(self, milestone):
        return Milestone(payload=np.zeros(4, np.float32))


def fake_obs(k: int) -> dict:
    s = np.zeros(16, np.float32)
    s[:4] = [0.1 * k, -0.2, 0.3 + 0.05 * k, 0.0]
    return {"state": s}
