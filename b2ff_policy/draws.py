"""Noise draws: every failure instance run K times, to tell skill from luck.

Outcomes after a failure are partly chaotic: a tiny change of the executed actions flips some of them.
One run per instance (draw 0, exactly the run without draws) cannot tell a rule's skill from its luck,
so an evaluation may run K draws per instance. Draw j > 0 adds N(0, sigma^2) to every executed action
(clipped to the action box) from the decision point where the controlled trigger enters (the env's
``info["recovery_entry"]`` is set: the first decision point after the injection), whatever trigger the
run uses, so ``no-fix``'s expected success does not depend on the trigger and the failure context
(o_f, H_f, C_f) is the same in every draw. With ``draw_from="start"`` the noise starts at the first
step: the failure context itself moves a little, and each draw is a context of its own.

The noise is a pure function of (run seed, instance id, draw, episode sim step): every rule of one draw
meets the same noise (common random numbers, tighter pairs) and a branch restored from a snapshot
replays it exactly. A policy that is not declared ``deterministic`` gets its draws from its own seeds
instead (``draw_seed``; no action noise): its contexts move with the seed.
"""

from __future__ import annotations

import hashlib
from typing import Any

import numpy as np

DRAW_FROM = ("trigger", "start")  # where the action noise of draws j > 0 starts


def _hash64(text: str) -> int:
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:8], "little")


def draw_seed(seed: int, draw: int) -> int:
    """The policy seed of draw ``draw`` for a policy not declared deterministic (draw 0: ``seed``)."""
    return seed if draw == 0 else _hash64(f"draw-seed/{seed}/{draw}") % 2**31


SEED_DRAWS = "policy seeds (not declared deterministic: no action noise)"  # how such a policy's rows say it


def noise_label(sigma: float, start: str) -> str:
    """What the draws j > 0 of a run are, as its rows record it (a resume with another is refused)."""
    return f"N(0,{sigma:g}^2) from {start}"


class ActionNoise:
    """The executed-action noise of one (instance, draw): ``noise(chunk, info)`` is the chunk the env runs.

    ``info`` is the env's info at the decision point (its ``episode_sim_steps`` numbers the chunk's
    rows). Draw 0 returns every chunk unchanged, but records in ``used`` whether a draw j > 0 would have
    perturbed one (so the harness knows whether a prefix is the same in every draw)."""

    def __init__(self, seed: int, instance_id: str, draw: int, sigma: float, start: str = "trigger") -> None:
        if start not in DRAW_FROM:
            raise ValueError(f"draw_from {start!r} is not one of {', '.join(DRAW_FROM)}")
        if draw < 0 or sigma < 0:
            raise ValueError(f"draw and sigma must be >= 0, got {draw}, {sigma}")
        self.key = _hash64(f"draw-noise/{seed}/{instance_id}")
        self.draw, self.sigma, self.start = int(draw), float(sigma), start
        self.used = False

    def reaching_prefix(self) -> dict[str, Any]:
        """What of this draw's noise a prefix up to the trigger can meet (the recovery-entry cache's key):
        none when it starts at the trigger, else this draw's own."""
        if self.start == "trigger":
            return {"noise": "from the trigger"}
        return {"noise": "from the start", "key": self.key, "draw": self.draw, "sigma": self.sigma}

    def active(self, info: dict[str, Any]) -> bool:
        """Whether a chunk run at this decision point is perturbed (in a draw j > 0)."""
        return self.start == "start" or info.get("recovery_entry") is not None

    def eps(self, step: int) -> np.ndarray:
        """(7,) float64: the noise added to the action executed at episode sim step ``step``."""
        return np.random.default_rng([self.key, self.draw, int(step)]).normal(0.0, self.sigma, 7)

    def __call__(self, chunk: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        """``chunk`` ((L, 7), or (7,) for one action) as executed in this draw."""
        if not self.active(info):
            return chunk
        self.used = True
        if self.draw == 0 or self.sigma == 0.0:
            return chunk
        t0 = int(info.get("episode_sim_steps", 0))
        rows = np.atleast_2d(np.asarray(chunk, np.float64))
        noisy = rows + np.stack([self.eps(t0 + i) for i in range(len(rows))])
        return np.clip(noisy, -1.0, 1.0).reshape(np.shape(chunk))
