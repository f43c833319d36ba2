"""An example adapter: an image-reading foresight VLA behind ``ForesightPolicy`` (README "Wrap your own VLA").

    b2ff leaderboard --policy b2ff_policy.examples.image_policy:make_policy --suites Object --n 3

``ToyImageVLA`` stands in for your model: it reads the agent-view camera only and exposes the two
calls a foresight VLA has (paper Eq. (1)): generate the future (a subgoal) from the present, and
generate an action chunk toward a given subgoal. It is tiny, untrained and deterministic (fixed random
projections, numpy only), so it does not solve tasks: it shows the plumbing. ``ImageForesightAdapter``
is the part you write for a real model: it maps the model's calls onto the protocol's methods.

Its milestones are dicts like an image-token VLA's: ``tokens`` (discrete codes of a coarse future
image, VQ-style) and ``latent`` (a continuous embedding); each carries its decoded image for the bank
filmstrip. It declares what the harness may rely on (``protocol``): ``obs_mode = "rgb"`` (the env
renders the camera at each decision point), ``deterministic`` (shared-prefix branching),
``jitter_milestone`` (noise on the latent only: codes are discrete) and ``fingerprint``.
"""

from __future__ import annotations

import hashlib
from typing import Any

import numpy as np
from numpy.typing import NDArray

from b2ff_policy.policies import source_hash
from b2ff_policy.protocol import ActionChunk, Milestone, TaskInfo

CAMERA = "agentview_image"


class ToyImageVLA:
    """Stand-in model: image -> (tokens, latent); latent -> next latent; (latent, goal latent) -> chunk."""

    def __init__(self, *, seed: int = 0, grid: int = 8, dim: int = 32, chunk_length: int = 10) -> None:
        rng = np.random.default_rng(seed)
        self.grid, self.dim, self.chunk_length = grid, dim, chunk_length
        self.w_enc = rng.normal(0, 1 / np.sqrt(grid * grid * 3), (grid * grid * 3, dim)).astype(np.float32)
        self.w_dec = np.linalg.pinv(self.w_enc).astype(np.float32)  # latent -> coarse image
        self.w_act = rng.normal(0, 1 / np.sqrt(dim), (dim, 7)).astype(np.float32)
        self.drift = rng.normal(0, 0.15, dim).astype(np.float32)  # what "the future" looks like
        self.task_bias = np.zeros(dim, np.float32)

    def set_instruction(self, instruction: str) -> None:
        # an instruction embedding: a fixed function of the text (a real VLA tokenises it)
        h = np.frombuffer(instruction.encode().ljust(self.dim, b" ")[: self.dim], np.uint8).astype(np.float32)
        self.task_bias = (h - h.mean()) / (h.std() + 1e-6) * 0.02

    def perceive(self, image: NDArray[np.uint8]) -> tuple[NDArray[np.int16], NDArray[np.float32]]:
        """(grid*grid*3,) codes of the image average-pooled to a grid, 8 levels each; and its latent."""
        img = np.asarray(image, np.float32) / 255.0
        h, w = img.shape[0] // self.grid, img.shape[1] // self.grid
        pooled = img[: h * self.grid, : w * self.grid].reshape(self.grid, h, self.grid, w, 3).mean((1, 3))
        tokens = np.clip(np.round(pooled * 7), 0, 7).astype(np.int16).reshape(-1)
        return tokens, self.latent_of(tokens)

    def latent_of(self, tokens: NDArray[np.int16]) -> NDArray[np.float32]:
        return (tokens.astype(np.float32) / 7.0 - 0.5) @ self.w_enc

    def tokens_of(self, latent: NDArray[np.float32]) -> NDArray[np.int16]:
        return np.clip(np.round((latent @ self.w_dec + 0.5) * 7), 0, 7).astype(np.int16)

    def future(self, latent: NDArray[np.float32]) -> NDArray[np.float32]:
        """The subgoal one chunk ahead (the future marginal)."""
        return (latent + self.drift + self.task_bias).astype(np.float32)

    def actions(self, latent: NDArray[np.float32], goal: NDArray[np.float32]) -> ActionChunk:
        """An (L, 7) chunk toward ``goal``, easing in over the chunk."""
        a = np.tanh((goal - latent) @ self.w_act)
        ramp = np.linspace(0.5, 1.0, self.chunk_length, dtype=np.float32)[:, None]
        return np.clip(ramp * a[None], -1.0, 1.0).astype(np.float32)

    def image_of(self, tokens: NDArray[np.int16], size: int = 64) -> NDArray[np.uint8]:
        """The coarse image the codes describe (for display)."""
        img = (tokens.reshape(self.grid, self.grid, 3).astype(np.float32) / 7.0 * 255).astype(np.uint8)
        k = max(1, size // self.grid)
        return np.repeat(np.repeat(img, k, axis=0), k, axis=1)


class ImageForesightAdapter:
    """``ForesightPolicy`` over a ``ToyImageVLA`` (swap in your model's calls)."""

    obs_mode = "rgb"  # the env renders its cameras at each decision point
    obs_keys = (CAMERA,)  # reads the agent-view image only
    deterministic = True  # no sampling state: every call is a pure function of its inputs

    def __init__(self, model: ToyImageVLA, suite: str | None = None) -> None:
        self.model, self.suite = model, suite
        self.chunk_length = model.chunk_length
        self.feature_dim = model.dim
        self.task: TaskInfo | None = None

    # ------------------------------------------------------------------ protocol
    def reset(self, instruction: str, *, seed: int | None = None, task: TaskInfo | None = None) -> None:
        self.model.set_instruction(instruction)
        self.task = task  # suite, task id, object names: unused by this model, there for yours

    def milestone_from_obs(self, obs: dict[str, Any]) -> Milestone:
        tokens, latent = self.model.perceive(_image(obs))
        return self._milestone(tokens, latent, index=0)

    def imagine(self, milestone: Milestone) -> Milestone:
        latent = self.model.future(milestone.payload["latent"])
        idx = None if milestone.index is None else milestone.index + 1
        return self._milestone(self.model.tokens_of(latent), latent, index=idx)

    def predict(self, obs: dict[str, Any]) -> tuple[Milestone, ActionChunk]:
        v = self.imagine(self.milestone_from_obs(obs))
        v = Milestone(payload=v.payload, images=v.images)  # predicted online: no bank index
        return v, self.act(obs, v)

    def act(self, obs: dict[str, Any], milestone: Milestone) -> ActionChunk:
        _, latent = self.model.perceive(_image(obs))
        return self.model.actions(latent, np.asarray(milestone.payload["latent"], np.float32))

    def encode(self, x: dict[str, Any] | Milestone) -> NDArray[np.float32]:
        if isinstance(x, Milestone):
            return np.asarray(x.payload["latent"], np.float32).copy()
        return self.model.perceive(_image(x))[1].astype(np.float32)

    # ------------------------------------------------------------------ optional (protocol.*)
    def jitter_milestone(
        self, milestone: Milestone, rng: np.random.Generator, sigma: float, reference: Milestone
    ) -> Milestone:
        """Noise on the continuous latent only (the codes are discrete; they follow the latent)."""
        lat = np.asarray(milestone.payload["latent"], np.float32)
        scale = np.abs(lat - np.asarray(reference.payload["latent"], np.float32)) + 1e-3
        noisy = (lat + rng.normal(0.0, sigma, lat.shape) * scale).astype(np.float32)
        return self._milestone(self.model.tokens_of(noisy), noisy, index=None)

    def fingerprint(self) -> dict[str, Any]:

        m = self.model
        weights = np.concatenate([m.w_enc.ravel(), m.w_act.ravel(), m.drift])
        return {
            "policy": "toy-image-vla",
            "version": 1,
            "code": source_hash(ImageForesightAdapter),
            "weights": hashlib.sha256(weights.tobytes()).hexdigest()[:16],
        }

    # ------------------------------------------------------------------ internals
    def _milestone(self, tokens: NDArray[np.int16], latent: NDArray[np.float32], index: int | None) -> Milestone:
        return Milestone(
            payload={"tokens": tokens, "latent": latent.astype(np.float32)},
            images={CAMERA: self.model.image_of(tokens)},
            index=index,
        )


def _image(obs: dict[str, Any]) -> NDArray[np.uint8]:
    if CAMERA not in obs:
        raise KeyError(f"this policy reads obs[{CAMERA!r}]: make the env with obs_mode='rgb' or 'rgb+state'")
    return np.asarray(obs[CAMERA])


def make_policy(suite: str, seed: int = 0, chunk_length: int = 10) -> ImageForesightAdapter:
    """The factory a policy spec names: ``--policy b2ff_policy.examples.image_policy:make_policy,seed=1``."""
    return ImageForesightAdapter(ToyImageVLA(seed=seed, chunk_length=chunk_length), suite=suite)
