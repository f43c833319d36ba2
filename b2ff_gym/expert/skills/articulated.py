"""Articulated-fixture skills of the scripted expert: open / close a drawer, turn a stove knob, close a
hinged door."""

from __future__ import annotations

from typing import TYPE_CHECKING

import mujoco
import numpy as np
from numpy.typing import NDArray

from b2ff_gym.expert.scene import (
    CLOSE,
    EMPTY_WIDTH,
    MAX_WIDTH,
    OPEN,
    ROBOT_BASE_XY,
    Grasp,
    Scene,
    pitched,
    toward_base,
    wrap_angle,
    yaw_rot,
)
from b2ff_gym.expert.skills.base import Skill

if TYPE_CHECKING:
    from b2ff_gym.expert.planner import ScriptedExpert


class Articulated(Skill):
    """Shared state of skills acting on one joint: axis, anchor, the moving body's geoms."""

    def __init__(self, expert: ScriptedExpert, goal: list[str], joint: str) -> None:
        super().__init__(expert, goal)
        m = self.s.model
        self.joint = joint
        self.jid = m.joint(joint).id
        self.body = int(m.jnt_bodyid[self.jid])
        collides = (m.geom_contype != 0) | (m.geom_conaffinity != 0)
        self.jgeoms = np.flatnonzero((m.geom_bodyid == self.body) & collides)

    @property
    def axis(self) -> NDArray[np.float64]:
        return self.s.data.xaxis[self.jid].copy()

    @property
    def anchor(self) -> NDArray[np.float64]:
        return self.s.data.xanchor[self.jid].copy()

    @property
    def q(self) -> float:
        return self.s.joint_qpos(self.joint)

    def geom_boxes(self) -> list[tuple[NDArray[np.float64], NDArray[np.float64]]]:
        m, d = self.s.model, self.s.data
        out = []
        for g in self.jgeoms:
            r = d.geom_xmat[g].reshape(3, 3)
            c = d.geom_xpos[g] + r @ m.geom_aabb[g][:3]
            h = np.abs(r) @ m.geom_aabb[g][3:]
            out.append((c - h, c + h))
        return out


def fixture_joint(scene: Scene, region: str) -> str:
    """``wooden_cabinet_1_middle_region`` -> ``wooden_cabinet_1_middle_level``; ``microwave_1`` -> its hinge."""
    m = scene.model
    cand = region.replace("_region", "_level")
    if cand != region and mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, cand) >= 0:
        return cand
    joints = [
        mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j)
        for j in range(m.njnt)
        if (mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j) or "").startswith(region)
        and m.jnt_type[j] in (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE)
    ]
    if len(joints) != 1:
        raise ValueError(f"cannot tell which joint {region!r} refers to (candidates: {joints})")
    return str(joints[0])


class Drawer(Articulated):
    """``Open`` / ``Close`` a drawer (slide joint). Open: a side grasp of the handle bar (fingers pointing
    at the cabinet, closing vertically) and a pull; close: a push on the handle with the fingers closed
    (closing horizontally, so the hand stays clear of the table and the drawers above)."""

    name = "drawer"
    PUSH_AWAY = 0.3  # push pose: share of "away from the robot" in the finger direction
    PUSH_TILT = 1.7  # push pose: share of "down"
    upright_tol_deg = 25.0  # after the drawer: turn toward top-down until this close (the next approach turns the rest)
    OPEN_AWAY = 0.5  # pull grasp: share of "away from the robot" in the finger direction

    def __init__(self, expert: ScriptedExpert, goal: list[str], joint: str | None = None) -> None:
        super().__init__(expert, goal, joint or fixture_joint(expert.scene, goal[1]))
        self.opening = goal[0].lower() == "open"
        self.phase = "pre"

    @property
    def u(self) -> NDArray[np.float64]:
        """Unit direction in which the drawer opens (the joint's range is negative: -axis)."""
        a = -self.axis
        a[2] = 0.0
        return a / np.linalg.norm(a)

    def handle(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(centre, front point) of the geom that protrudes furthest along ``u`` (the handle bar)."""
        u = self.u
        lo, hi = self._handle_box()
        c = (lo + hi) / 2
        return c, c + u * (np.abs(hi - lo) @ np.abs(u)) / 2

    def _handle_box(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        boxes = self.geom_boxes()
        return boxes[int(np.argmax([max(lo @ self.u, hi @ self.u) for lo, hi in boxes]))]

    def _near_end(self, c: NDArray[np.float64]) -> NDArray[np.float64]:
        """The point of the handle bar nearest the robot's base, kept 2.5 cm inside the bar's ends."""
        along = np.cross([0.0, 0.0, 1.0], self.u)
        lo, hi = self._handle_box()
        ends = sorted([float(lo @ along), float(hi @ along)])
        if ends[1] - ends[0] < 0.05:
            return c
        want = float(np.clip(ROBOT_BASE_XY @ along[:2], ends[0] + 0.025, ends[1] - 0.025))
        return c + (want - c @ along) * along

    def _err(self, target: NDArray[np.float64]) -> float:
        """Distance from the eef to ``target`` on the handle line: the offset along the bar does not
        count while the eef is over the bar (1.5 cm from its ends), since the arm near its reach may not
        slide along it."""
        s = self.s
        along = np.cross([0.0, 0.0, 1.0], self.u)
        lo, hi = self._handle_box()
        ends = sorted([float(lo @ along), float(hi @ along)])
        d = s.eef - target
        if ends[0] + 0.015 < s.eef @ along < ends[1] - 0.015:
            d = d - (d @ along) * along
        return float(np.linalg.norm(d))

    def _rot(self) -> NDArray[np.float64]:
        if self.opening:  # fingers horizontal into the cabinet, closing vertically around the bar; also
            # pointing away from the robot when the drawer opens sideways: the wrist stays within reach
            a = -self.u - self.OPEN_AWAY * toward_base(self.handle()[0])
            a[2] = 0.0
            return pitched(a, np.array([0.0, 0.0, 1.0]))
        # push: fingers tilted 45 deg down into the cabinet; the hand stays up and back, clear of the
        # drawers above, and the wrist stays in reach
        c, _ = self.handle()
        away = -toward_base(c)  # fingers also point away from the robot: the forearm stays on its side
        a = -self.u + self.PUSH_AWAY * away - self.PUSH_TILT * np.array([0.0, 0.0, 1.0])
        return pitched(a, np.cross([0.0, 0.0, 1.0], a))

    def act(self) -> NDArray[np.float64] | None:
        s, x, u = self.s, self.x, self.u
        done = s.predicate(self.goal)
        if self.retries > self.cfg.max_retries:
            return None
        c, front = self.handle()
        if self.opening:  # grasp the bar at its end nearest the robot (2.5 cm in): a stretched arm jams
            c = self._near_end(c)
        rot = self._rot()
        grip = OPEN if self.opening else CLOSE
        if self.phase in ("pre", "align") and done:
            return None if x.yaw_error(0.0) < np.deg2rad(8) else x.move(s.eef, yaw=0.0, grip=OPEN, k=1.0)
        if self.phase == "pre":
            standoff = 0.16 if self.opening else 0.07  # a push needs little room (and a wine rack may be near)
            target = c + u * standoff + np.array([0.0, 0.0, 0.05])
            perp = np.cross([0.0, 0.0, 1.0], u)
            beside = abs((s.eef - c) @ perp) > 0.15
            if not beside and s.eef @ u < (c @ u) + 0.02:  # over / behind the handle: back off along u first
                target = s.eef + u * 0.1
                target[2] = max(target[2], c[2] + 0.05)
            a = x.move(target, grip=grip, rot=rot)
            if np.linalg.norm(s.eef - target) < 0.02 and x.rot_error(rot) < np.deg2rad(10):
                self.phase = "align"
            return a
        if self.phase == "align":
            target = c + u * (0.1 if self.opening else 0.05)
            a = x.move(target, grip=grip, rot=rot)
            err = self._err(target)
            # near the arm's reach the last centimetres may not come: go on once stalled close enough
            if (err < 0.01 and x.rot_error(rot) < np.deg2rad(6)) or (
                x.stalled and err < 0.03 and x.rot_error(rot) < np.deg2rad(8)
            ):
                self.phase = "insert" if self.opening else "push"
            return a
        if self.phase == "insert":
            target = c.copy()
            a = x.move(target, grip=OPEN, rot=rot, k=self.cfg.k_descend)
            if self._err(target) < 0.006 or (x.stalled and self._err(target) < 0.02):
                self.phase = "close"
            return a
        if self.phase == "close":
            a = x.move(c, grip=CLOSE, rot=rot, k=self.cfg.k_descend)
            if s.finger_speed < self.cfg.finger_settled and x.grip_cmd_held(CLOSE) and s.width < MAX_WIDTH - 0.01:
                self.phase = "pull" if s.width > EMPTY_WIDTH else "back"
                if s.width <= EMPTY_WIDTH:
                    self.retries += 1
            return a
        if self.phase == "pull":
            target = c + u * 0.05
            a = x.move(target, grip=CLOSE, rot=rot)
            if self._err(c) > 0.03 or s.width < EMPTY_WIDTH:  # slipped off the handle
                self.retries += 1
                self.phase = "release"
            elif done and self.q < -0.15 or (done and x.stalled):
                self.phase = "release"
            return a
        if self.phase == "push":
            target = front - u * 0.03
            target[2] = c[2]
            a = x.move(target, grip=CLOSE, rot=rot)
            if done:
                self.phase = "back"
            elif x.stalled and np.linalg.norm(s.eef - front) > 0.04:  # lost the handle
                self.retries += 1
                self.phase = "back"
            return a
        if self.phase == "release":  # open while backing off along the pull (the fingers slide off the bar)
            if not hasattr(self, "back_target"):
                self.back_target = s.eef + u * 0.06
            a = x.move(self.back_target, grip=OPEN, rot=rot, k=0.5)
            if s.width > MAX_WIDTH - 0.01 or (s.finger_speed < self.cfg.finger_settled and x.grip_cmd_held(OPEN)):
                self.phase = "back"
            return a
        if self.phase == "back":
            if not hasattr(self, "back_target"):
                self.back_target = s.eef + u * 0.1
            a = x.move(self.back_target, grip=OPEN, rot=rot)
            if np.linalg.norm(s.eef - self.back_target) < 0.02:
                if done:
                    self.phase = "upright"
                else:
                    del self.back_target
                    self.phase = "pre"
            return a
        if self.phase == "upright":  # back to top-down on the way to the reset pose, before the next skill
            a = x.move(x.home, yaw=0.0, grip=OPEN, k=1.0)
            if x.yaw_error(0.0) < np.deg2rad(self.upright_tol_deg):
                return None
            return a
        raise AssertionError(self.phase)


class TurnKnob(Articulated):
    """``TurnOn`` the stove: grasp the knob bar top-down at its hinge and turn the wrist (+yaw)."""

    name = "turn_knob"
    TURN = 0.9  # rad of wrist rotation per attempt (TurnOn needs the knob >= 0.5 rad)

    def __init__(self, expert: ScriptedExpert, goal: list[str]) -> None:
        m = expert.scene.model
        joints = [
            mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j)
            for j in range(m.njnt)
            if (mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j) or "").startswith(goal[1])
            and m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE
        ]
        if len(joints) != 1:
            raise ValueError(f"cannot tell which knob turns {goal[1]!r} on (hinges: {joints})")
        super().__init__(expert, goal, str(joints[0]))
        self.phase = "approach"
        self.on = goal[0].lower() == "turnon"

    def _grasp(self) -> Grasp:
        boxes = self.geom_boxes()
        tall = max(boxes, key=lambda b: b[1][2])
        lo, hi = tall
        corners = np.array([[xx, yy] for xx in (lo[0], hi[0]) for yy in (lo[1], hi[1])])
        # closing across the bar's narrow side
        best = None
        for yaw in np.deg2rad(np.arange(-90, 90, 7.5)):
            cdir = yaw_rot(yaw)[:2, 1]
            w = np.ptp(corners @ cdir)
            cost = w + 0.002 * abs(yaw)
            if best is None or cost < best[0]:
                best = (cost, yaw, w)
        anchor = self.anchor
        pos = np.array([anchor[0], anchor[1], hi[2] - 0.012])
        return Grasp(pos=pos, yaw=float(best[1]), width=float(best[2]))

    def act(self) -> NDArray[np.float64] | None:
        s, x, cfg = self.s, self.x, self.cfg
        done = s.predicate(self.goal)
        sign = float(np.sign(self.axis[2]) or 1.0) * (1.0 if self.on else -1.0)
        if self.retries > cfg.max_retries:
            return None
        if self.phase in ("approach", "descend") and done:
            return None
        if self.phase == "approach":
            if not hasattr(self, "g"):
                self.g = self._grasp()
            g = self.g
            hover = g.pos + np.array([0.0, 0.0, cfg.hover])
            a = x.move(hover, yaw=g.yaw, grip=OPEN)
            if (
                np.linalg.norm(s.eef - hover) < 0.012
                and x.yaw_error(g.yaw) < np.deg2rad(cfg.yaw_tol_deg)
                and s.width > MAX_WIDTH - 0.01
            ):
                self.phase = "descend"
            return a
        if self.phase == "descend":
            a = x.move(self.g.pos, yaw=self.g.yaw, grip=OPEN, k=cfg.k_descend)
            if np.linalg.norm(s.eef - self.g.pos) < 0.006 or (x.stalled and s.eef[2] < self.g.pos[2] + 0.02):
                self.phase = "close"
            return a
        if self.phase == "close":
            a = x.move(self.g.pos, yaw=self.g.yaw, grip=CLOSE, k=cfg.k_descend)
            if s.finger_speed < cfg.finger_settled and x.grip_cmd_held(CLOSE) and s.width < MAX_WIDTH - 0.01:
                self.turn_to = x.current_yaw() + sign * self.TURN
                self.phase = "turn"
            return a
        if self.phase == "turn":
            a = x.move(self.g.pos, yaw=self.turn_to, grip=CLOSE, k=cfg.k_descend)
            if (done and abs(self.q) > 0.6) or x.yaw_error(self.turn_to) < np.deg2rad(4):
                self.phase = "release"
            return a
        if self.phase == "release":
            a = x.move(s.eef, yaw=x.current_yaw(), grip=OPEN)
            if s.width > MAX_WIDTH - 0.01 or (s.finger_speed < cfg.finger_settled and x.grip_cmd_held(OPEN)):
                self.up = s.eef + np.array([0.0, 0.0, 0.08])
                self.phase = "retreat"
            return a
        if self.phase == "retreat":
            a = x.move(self.up, yaw=x.current_yaw(), grip=OPEN)
            if np.linalg.norm(s.eef - self.up) < 0.02:
                if done:
                    return None
                self.retries += 1
                del self.g
                self.phase = "approach"
            return a
        raise AssertionError(self.phase)


class Door(Articulated):
    """``Close`` a hinged door (microwave): push its outer face along the closing arc with closed fingers."""

    name = "door"

    def __init__(self, expert: ScriptedExpert, goal: list[str]) -> None:
        super().__init__(expert, goal, fixture_joint(expert.scene, goal[1]))
        self.phase = "pre"
        lo, hi = self.jnt_range = expert.scene.model.jnt_range[self.jid]
        # closed end of the range: the one nearer 0 (LIBERO doors close at 0)
        self.q_closed = 0.0 if lo <= 0.0 <= hi else (lo if abs(lo) < abs(hi) else hi)

    def geometry(self) -> tuple[NDArray[np.float64], float, float, NDArray[np.float64], NDArray[np.float64]]:
        """(door direction d from the hinge, length, mid height, tangent t of the closing motion, hinge)."""
        boxes = self.geom_boxes()
        big = max(boxes, key=lambda b: float(np.prod(np.maximum(b[1] - b[0], 1e-3))))
        lo, hi = big
        h = self.anchor
        pts = np.array([[xx, yy] for xx in (lo[0], hi[0]) for yy in (lo[1], hi[1])])
        far = pts[np.argmax(np.linalg.norm(pts - h[:2], axis=1))]
        d = np.array([*(far - h[:2]), 0.0])
        length = float(np.linalg.norm(d))
        d /= max(length, 1e-6)
        sign = float(np.sign(self.q_closed - self.q) or 1.0)
        t = sign * np.cross(self.axis, d)
        t[2] = 0.0
        t /= max(np.linalg.norm(t), 1e-6)
        return d, length, float((lo[2] + hi[2]) / 2), t, h

    def act(self) -> NDArray[np.float64] | None:
        s, x = self.s, self.x
        done = s.predicate(self.goal)
        if self.retries > self.cfg.max_retries or (self.phase == "pre" and done):
            return None
        d, length, zmid, t, h = self.geometry()
        yaw = wrap_angle(float(np.arctan2(d[1], d[0])) - np.pi / 2)  # closing axis along the door: hand parallel to it
        yaw = wrap_angle(yaw + np.pi) if abs(yaw) > np.pi / 2 else yaw
        contact = h + d * 0.75 * length
        contact[2] = zmid
        if self.phase == "pre":
            target = contact - t * 0.06
            high = target + np.array([0.0, 0.0, 0.15])
            goal_pt = high if np.linalg.norm(s.eef[:2] - target[:2]) > 0.02 else target
            a = x.move(goal_pt, yaw=yaw, grip=CLOSE)
            if np.linalg.norm(s.eef - target) < 0.015:
                self.phase = "push"
            return a
        if self.phase == "push":
            target = contact + t * 0.03
            a = x.move(target, yaw=yaw, grip=CLOSE)
            if done:
                self.back = s.eef - t * 0.1  # straight back out first: up would catch the cabinet's top
                self.phase = "back"
            elif np.linalg.norm(s.eef[:2] - contact[:2]) > 0.08:  # lost the door
                self.retries += 1
                self.phase = "pre"
            return a
        if self.phase == "back":
            a = x.move(self.back, yaw=yaw, grip=CLOSE)
            if np.linalg.norm(s.eef - self.back) < 0.02 or (x.stalled and done):
                return None
            return a
        raise AssertionError(self.phase)
