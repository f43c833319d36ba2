"""Push skill of the scripted expert: drag a flat, wide object (a plate) that no top-down grasp holds."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from b2ff_gym.expert.scene import CLOSE, hand_collision_cost
from b2ff_gym.expert.skills.base import Skill

if TYPE_CHECKING:
    from b2ff_gym.expert.planner import ScriptedExpert


class Push(Skill):
    """``On obj <table region>`` for a flat, wide object (a plate) that no top-down grasp holds: lower
    the closed fingers into it and drag it by its inner rim, servoing its centre onto the region.
    Entering from above needs no free space beside the plate (it often stands by the cabinet)."""

    name = "push"

    def __init__(self, expert: ScriptedExpert, goal: list[str]) -> None:
        super().__init__(expert, goal)
        self.obj, self.target = goal[1], goal[2]
        self.phase = "enter"

    def act(self) -> NDArray[np.float64] | None:
        s, x, cfg = self.s, self.x, self.cfg
        done = s.predicate(self.goal)
        lo, hi = s.bounds(self.obj)
        c = (lo + hi) / 2
        err = s.site(self.target)[:2] - c[:2]
        exclude = s.robot_bodies
        if self.retries > cfg.max_retries:
            return None
        if self.phase == "enter":
            if done:
                return None
            floor = s.surface_z(c[:2], exclude, z0=hi[2] + 0.05)
            p = np.array([c[0], c[1], floor - 0.004])  # press lightly on the floor: rim and friction drag it
            if not hasattr(self, "yaw"):  # the hand's long side where it hits nothing (a cabinet is often near)
                others = np.array([s.geom_corners(g) for n in s.bodies if n != self.obj for g in s.geoms[n]])
                self.yaw = min((0.0, np.pi / 2, np.pi / 4, -np.pi / 4), key=lambda y: hand_collision_cost(p, y, others))
            if np.linalg.norm(s.eef[:2] - p[:2]) > 0.015:
                return x.move(np.array([p[0], p[1], max(s.eef[2], hi[2] + 0.08)]), yaw=self.yaw, grip=CLOSE)
            a = x.move(p, yaw=self.yaw, grip=CLOSE, k=cfg.k_descend)
            if abs(s.eef[2] - p[2]) < 0.003 or (x.stalled and s.eef[2] < p[2] + 0.02):
                self.z = p[2]
                self.phase = "drag"
            return a
        if self.phase == "drag":
            step = err * min(1.0, 0.05 / max(float(np.linalg.norm(err)), 1e-6))
            target = np.array([*(s.eef[:2] + step), self.z])
            a = x.move(target, yaw=self.yaw, grip=CLOSE, k=cfg.k_descend)
            if np.linalg.norm(err) < 0.01 or (done and np.linalg.norm(err) < 0.025):
                self.up = s.eef + np.array([0.0, 0.0, 0.1])
                self.phase = "retreat"
            elif np.linalg.norm(s.eef[:2] - c[:2]) > 0.5 * float(np.max(hi[:2] - lo[:2])) + 0.02:
                self.retries += 1  # slipped out of the plate
                self.up = s.eef + np.array([0.0, 0.0, 0.08])
                self.phase = "retreat"
            return a
        if self.phase == "retreat":
            a = x.move(self.up, yaw=self.yaw, grip=CLOSE)
            if np.linalg.norm(s.eef - self.up) < 0.02:
                if done:
                    return None
                self.phase = "enter"
            return a
        raise AssertionError(self.phase)
