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


class FakeInjectEnv:
    """A tiny chunked "-Inject-" env: the state drifts by the actions; a failure is injected at sim step
    ``inject_step`` (chunk length ``L``); success when the state's first coordinate exceeds ``goal``."""

    def __init__(self, L: int = 5, inject_step: int = 12, goal: float = 1.0, horizon: int = 100):
        self.L, self.inject_step, self.goal, self.horizon = L, inject_step, goal, horizon
        self.unwrapped = self
        self.action_chunk = L

    def reset(self, seed=None, options=None):
        self.t, self.s, self.injected = 0, np.zeros(16, np.float32), False
        return {"state": self.s.copy()}, self._info()

    def _info(self):
        info = {"instruction": "fake", "episode_sim_steps": self.t, "failure": {"injected": self.injected}}
        if self.injected:
            info["recovery_entry"] = -(-self.inject_step // self.L)
            info["failure"]["sim_step"] = self.inject_step
        return info

    def step(self, chunk):
        for a in chunk:
            self.s[:4] += 0.02 * a[:4]
            self.t += 1
            if self.t == self.inject_step:
                self.injected = True
                self.s[0] -= 0.3
        done = bool(self.s[0] > self.goal)
        return {"state": self.s.copy()}, float(done), done, (not done and self.t >= self.horizon), self._info()

    def snapshot(self):
        return (self.t, self.s.copy(), self.injected)

    def restore(self, snap):
        self.t, s, self.injected = snap
        self.s = s.copy()
        return {"state": self.s.copy()}, self._info()


class DeterministicFake(FakeForesightPolicy):
    """Noise-free, so no call changes its outputs: shared-prefix branching is exact."""

    deterministic = True

    def __init__(self) -> None:
        super().__init__(noise=0.0)


def fake_instance(i: int = 0, ftype: str = "object_xy") -> dict:
    return {
        "id": f"fake-{i:03d}",
        "suite": "Fake",
        "task_id": 0,
        "init_state_id": i,
        "failure": {"type": ftype, "bin": 1},
    }


class ReturnsNaN(FakeForesightPolicy):
    def act(self, obs, milestone):
        return np.full((self.chunk_length, 7), np.nan, np.float32)


def make_fake(suite: str, noise: float = 0.0, deterministic: bool = True):
    """A policy factory as a ``module:factory`` spec names it (``fake_policies:make_fake,noise=0.0``)."""
    p = DeterministicFake() if deterministic and noise == 0.0 else FakeForesightPolicy(noise=noise)
    p.suite = suite
    return p


class TaskRecorder(DeterministicFake):
    """Records the ``task`` each reset receives (the new optional keyword)."""

    def __init__(self) -> None:
        super().__init__()
        self.tasks = []

    def reset(self, instruction, *, seed=None, task=None):
        super().reset(instruction, seed=seed)
        self.tasks.append(task)


class DictPayload(DeterministicFake):
    """Milestones with a dict payload (discrete codes + a continuous part)."""

    def _wrap(self, m):
        return Milestone(payload={"codes": np.round(m.payload * 10).astype(np.int16), "x": m.payload}, index=m.index)

    def milestone_from_obs(self, obs):
        return self._wrap(super().milestone_from_obs(obs))

    def imagine(self, milestone):
        return self._wrap(super().imagine(Milestone(milestone.payload["x"], index=milestone.index)))

    def act(self, obs, milestone):
        return super().act(obs, Milestone(milestone.payload["x"]))

    def predict(self, obs):
        v = self.imagine(self.milestone_from_obs(obs))
        return Milestone(v.payload), self.act(obs, v)

    def encode(self, x):
        return super().encode(Milestone(x.payload["x"]) if isinstance(x, Milestone) else x)


class DictMilestones(DictPayload):
    """A dict payload and the policy's own jitter (continuous part only)."""

    jittered = 0

    def jitter_milestone(self, milestone, rng, sigma, reference):
        DictMilestones.jittered += 1
        x = milestone.payload["x"] + rng.normal(0, sigma, 4).astype(np.float32)
        return Milestone(payload={"codes": milestone.payload["codes"], "x": x})


class NotAPolicy:
    chunk_length = 5

    def __init__(self, suite: str) -> None:
        self.suite = suite


class GymWrapped:
    """Like gymnasium's OrderEnforcing around an env: forwards reset/step, not snapshot/restore."""

    def __init__(self, env) -> None:
        self.env = env
        self.unwrapped = env.unwrapped

    def reset(self, **kw):
        return self.env.reset(**kw)

    def step(self, a):
        return self.env.step(a)
