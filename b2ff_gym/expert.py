"""A privileged, closed-loop scripted expert for every LIBERO task (issue 3).

It reads the task's BDDL goal (``parsed_problem['goal_state']``) and composes primitives -- pick and
place, open / close a drawer, turn the stove knob, close a door -- into 7-D OSC actions in the env's
own convention (delta position / rotation in [-1, 1], gripper -1 open .. +1 close).

Closed-loop: every ``act`` re-reads the sim (object poses, finger width, articulation angles), and
every phase change is triggered by the state (pose reached, fingers settled, object lifted), never by
a step counter -- so the expert also finishes a task from any mid-episode state, e.g. right after an
injected failure, and its actions are a function of the observation a learned policy could imitate.
Paper Sec. 4.1 defines a *recoverable* failure as one after which the task stays feasible; this
expert completing the task from the perturbed state is our checkable version of that.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import mujoco
import numpy as np
from numpy.typing import NDArray

from b2ff_gym import inject

OPEN, CLOSE = -1.0, 1.0  # LIBERO gripper command convention
DOWN = np.array([0.0, 0.0, -1.0])
COLLISION_GROUP = np.array([1, 0, 0, 0, 0, 0], dtype=np.uint8)  # robosuite: collision geoms in group 0
MAX_WIDTH = 0.078  # m: Panda finger opening (sum of the two finger joints)
EMPTY_WIDTH = 0.002  # m: fingers closed this far hold nothing (a bowl rim wall is ~4 mm)


@dataclasses.dataclass(frozen=True)
class ExpertConfig:
    """Gains and tolerances of the scripted expert."""

    k_pos: float = 2.0  # P gain on (target - eef) / 0.05 m, clipped to [-1, 1] (OSC delta scale 5 cm)
    k_descend: float = 1.5  # gentler gain on descents and placements
    k_lift: float = 2.0  # lift gain
    k_rot: float = 1.5  # P gain on the rotation-vector error / 0.5 rad
    xy_tol: float = 0.008  # m: pre-grasp / transport xy tolerance
    z_tol: float = 0.012  # m
    yaw_tol_deg: float = 6.0  # yaw tolerance before descending
    hover: float = 0.08  # m above the grasp point before descending
    clearance: float = 0.04  # m: carried object's bottom above the tallest surface on its way
    drop_gap: float = 0.015  # m: object bottom above the target surface when it is released
    stall_speed: float = 0.0015  # m/step: the eef counts as stalled below this (contact)
    finger_settled: float = 0.004  # rad/s-ish: finger joint speed below which the gripper has settled
    max_retries: int = 6  # re-grasps of one sub-goal before the expert moves on
    hold_tol: float = 0.03  # m: the object counts as held while it stays this close to its grasp offset


_HAND_BOXES = (
    (np.array([-0.035, -0.11, 0.02]), np.array([0.045, 0.11, 0.14]), 1.0),  # hand
    (np.array([-0.012, -0.05, -0.008]), np.array([0.012, 0.05, 0.03]), 4.0),  # open fingers
)
_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)


def _yaw_quat_rot(yaw: float) -> NDArray[np.float64]:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rotvec(r: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rotation vector of a 3x3 rotation matrix."""
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, r.reshape(-1))
    v = np.zeros(3)
    mujoco.mju_quat2Vel(v, q, 1.0)
    return v


def _wrap(a: float) -> float:
    return float((a + np.pi) % (2 * np.pi) - np.pi)


class Scene:
    """Privileged geometry of one raw LIBERO env: eef, fingers, object footprints, surfaces."""

    def __init__(self, raw_env: Any) -> None:
        self.raw = raw_env
        e = raw_env.env
        self.e = e
        self.model = e.sim.model._model
        self.data = e.sim.data._data
        robot = e.robots[0]
        self.eef_site = robot.eef_site_id
        self.finger_qpos = [self.model.jnt_qposadr[self.model.joint(j).id] for j in robot.gripper.joints]
        self.finger_dof = [self.model.jnt_dofadr[self.model.joint(j).id] for j in robot.gripper.joints]
        self.robot_bodies = set(
            int(b)
            for b in range(self.model.nbody)
            if (mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_BODY, b) or "").startswith(("robot0", "gripper0"))
        )
        names = list(e.objects_dict) + list(e.fixtures_dict)
        self.bodies = {n: inject.subtree_bodies(self.model, e.obj_body_id[n]) for n in names if n in e.obj_body_id}
        self.geoms: dict[str, NDArray[np.int64]] = {}
        body_of = self.model.geom_bodyid
        collides = (self.model.geom_contype != 0) | (self.model.geom_conaffinity != 0)
        for n, bs in self.bodies.items():
            self.geoms[n] = np.flatnonzero(np.isin(body_of, bs) & collides)
        self.body_owner = {int(b): n for n, bs in self.bodies.items() for b in bs}

    # ---------------------------------------------------------------- robot
    @property
    def eef(self) -> NDArray[np.float64]:
        return self.data.site_xpos[self.eef_site].copy()

    @property
    def eef_rot(self) -> NDArray[np.float64]:
        return self.data.site_xmat[self.eef_site].reshape(3, 3).copy()

    @property
    def width(self) -> float:
        q = self.data.qpos[self.finger_qpos]
        return float(abs(q[0] - q[1]))

    @property
    def finger_speed(self) -> float:
        return float(np.max(np.abs(self.data.qvel[self.finger_dof])))

    # ---------------------------------------------------------------- geometry
    def geom_corners(self, g: int) -> NDArray[np.float64]:
        """(8, 3) world corners of collision geom ``g``'s local bounding box."""
        aabb = self.model.geom_aabb[g]
        local = aabb[:3] + _SIGNS * aabb[3:]
        return self.data.geom_xpos[g] + local @ self.data.geom_xmat[g].reshape(3, 3).T

    def corners(self, name: str) -> NDArray[np.float64]:
        """(8 G, 3) world corners of the collision-geom boxes of object / fixture ``name``."""
        out = [self.geom_corners(g) for g in self.geoms[name]]
        return np.concatenate(out) if out else np.zeros((0, 3))

    def bounds(self, name: str) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        c = self.corners(name)
        return c.min(0), c.max(0)

    def pos(self, name: str) -> NDArray[np.float64]:
        return self.data.xpos[self.e.obj_body_id[name]].copy()

    def site(self, name: str) -> NDArray[np.float64]:
        return self.data.site_xpos[self.model.site(name).id].copy()

    def joint_qpos(self, joint: str) -> float:
        return float(self.data.qpos[self.model.jnt_qposadr[self.model.joint(joint).id]])

    def surface_z(self, xy: NDArray[np.float64], exclude: set[int], z0: float = 1.6) -> float:
        """Height of the first surface below ``(x, y, z0)``, skipping bodies in ``exclude``.

        Any geom of a kept body counts (visual meshes coincide with the collision ones; a ray started
        inside a box, after skipping its visual twin, would miss the box)."""
        start = np.array([xy[0], xy[1], z0])
        gid = np.zeros(1, dtype=np.int32)
        for _ in range(60):
            dist = mujoco.mj_ray(self.model, self.data, start, DOWN, None, 1, -1, gid)
            if dist < 0:
                return 0.0
            hit = start[2] - dist
            if int(self.model.geom_bodyid[int(gid[0])]) not in exclude:
                return float(hit)
            start = np.array([xy[0], xy[1], hit - 1e-4])
        return float(start[2])

    def predicate(self, pred: list[str]) -> bool:
        if pred[0] == "clear":  # expert-only sub-goal: ["clear", obj, joint]: obj is out of the drawer's way
            return not in_drawer_path(self, pred[1], pred[2])
        return bool(self.e._eval_predicate(pred))

    def drawer_sweep(self, joint: str) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """XY box a drawer covers once fully open (its current footprint stretched along the pull)."""
        m = self.model
        jid = m.joint(joint).id
        u = -self.data.xaxis[jid][:2]
        body = m.jnt_bodyid[jid]
        pts = np.concatenate(
            [self.geom_corners(g)[:, :2] for g in range(m.ngeom) if m.geom_bodyid[g] == body and m.geom_contype[g]]
        )
        left = max(0.0, 0.16 + self.joint_qpos(joint))  # travel still to come (range -0.16 .. 0)
        pts = np.concatenate([pts, pts + u * left])
        return pts.min(0), pts.max(0)


@dataclasses.dataclass
class Grasp:
    """A top-down grasp: eef position and yaw (0 = fingers close along world y)."""

    pos: NDArray[np.float64]
    yaw: float
    width: float  # expected object width between the fingers (m)


class Skill:
    """One sub-goal; ``act`` returns a 7-D action, or None once the skill is finished."""

    name = "skill"

    def __init__(self, expert: ScriptedExpert, goal: list[str]) -> None:
        self.x = expert
        self.s = expert.scene
        self.cfg = expert.cfg
        self.goal = goal
        self.phase = "start"
        self.retries = 0

    def act(self) -> NDArray[np.float64] | None:  # pragma: no cover - interface
        raise NotImplementedError


class PickPlace(Skill):
    """``On`` / ``In`` goals: reach, top-down grasp, lift, carry (servoing the object's xy), place."""

    name = "pick_place"
    drop_gap: float | None = None  # release height over the target surface (None: the config's)
    clearance: float | None = None  # carried object's bottom over what is on its way (None: the config's)
    carry_above: float | None = None  # start the carry once the object's bottom is this high (None: at lift_z)
    retreat_height = 0.08  # m: rise after the release
    release_margin: float | None = None  # retreat once the fingers are this much wider than the grasp (None: open)
    min_part_depth = 0.01  # m: a part thinner than this across the fingers' faces is no grasp candidate

    def __init__(self, expert: ScriptedExpert, goal: list[str]) -> None:
        super().__init__(expert, goal)
        self.obj = goal[1]
        self.target = goal[2]
        self.grasp: Grasp | None = None
        self.grasp_obj_pos: NDArray[np.float64] | None = None
        self.hold_offset: NDArray[np.float64] | None = None
        self.place_offset: NDArray[np.float64] | None = None
        self.phase = "approach"

    # ---------------------------------------------------------------- planning
    def _target_point(self) -> tuple[NDArray[np.float64], float]:
        """(xy, surface z) where the object should be released."""
        s = self.s
        if self.target in s.bodies:  # "On obj other_obj"
            lo, hi = s.bounds(self.target)
            xy = (lo[:2] + hi[:2]) / 2
        else:
            xy = s.site(self.target)[:2]
            joint = self.target.replace("_region", "_level")
            if mujoco.mj_name2id(s.model, mujoco.mjtObj.mjOBJ_JOINT, joint) >= 0:
                xy = self._drawer_opening(joint, xy)
            else:
                if self.place_offset is None:  # chosen once per carry: a free spot of the region
                    self.place_offset = self._free_spot(xy) - xy
                xy = xy + self.place_offset
        exclude = set(int(b) for b in s.bodies[self.obj]) | s.robot_bodies
        return xy, s.surface_z(xy, exclude)

    def _free_spot(self, center: NDArray[np.float64]) -> NDArray[np.float64]:
        """The point of the target region farthest from the other objects already there (two moka pots
        on one burner, two boxes in one basket), preferring the centre."""
        s = self.s
        size = s.model.site_size[s.model.site(self.target).id][:2]
        lo, hi = s.bounds(self.obj)
        radius = 0.5 * float(np.max(hi[:2] - lo[:2]))
        boxes = [s.bounds(n) for n in s.e.objects_dict if n != self.obj and n in s.bodies]
        best, best_score = center, -np.inf
        span = np.maximum(size - 0.01, 0.0)
        for dx in np.linspace(-span[0], span[0], 7):
            for dy in np.linspace(-span[1], span[1], 7):
                p = center + np.array([dx, dy])
                gap = min(
                    (float(np.linalg.norm(np.maximum(0.0, np.maximum(b[0][:2] - p, p - b[1][:2])))) for b in boxes),
                    default=1.0,
                )
                score = min(gap - radius, 0.02) - 0.1 * float(np.hypot(dx, dy))
                if score > best_score:
                    best, best_score = p, score
        return best

    def _drawer_opening(self, joint: str, site_xy: NDArray[np.float64]) -> NDArray[np.float64]:
        """Centre of the part of an open drawer that sticks out of the cabinet (the region site is the
        drawer's centre, partly under the drawer above)."""
        s = self.s
        jid = s.model.joint(joint).id
        u = -s.data.xaxis[jid][:2]
        u /= np.linalg.norm(u)
        body = s.model.jnt_bodyid[jid]
        geoms = [g for g in range(s.model.ngeom) if s.model.geom_bodyid[g] == body and s.model.geom_contype[g]]
        proj = np.concatenate([s.geom_corners(g)[:, :2] @ u for g in geoms])
        front = float(np.sort(proj)[-9]) if len(proj) > 16 else float(proj.max())  # skip the handle bar
        opened = -s.joint_qpos(joint)
        along = 0.5 * ((front - opened) + (front - 0.015))
        return site_xy + (along - site_xy @ u) * u

    def _plan_grasp(self) -> Grasp:
        s = self.s
        pts = s.corners(self.obj)
        lo, hi = pts.min(0), pts.max(0)
        height = hi[2] - lo[2]
        center = (lo + hi) / 2
        others = np.array([s.geom_corners(g) for n in s.bodies if n != self.obj for g in s.geoms[n]])
        best: tuple[float, Grasp] | None = None
        hollow = self._hollow(center, hi[2], height)
        # grasp height: near the top of tall objects, mid-height of flat ones
        z_sec = max(lo[2] + 0.012, hi[2] - 0.03) if height > 0.045 else lo[2] + min(0.012, height / 2)
        # the object's cross-section at that height (a moka pot's lid, not its handle and spout)
        per_geom = [s.geom_corners(g) for g in s.geoms[self.obj]]
        per_geom_arr = np.array(per_geom)
        sec = [c for c in per_geom if c[:, 2].min() <= z_sec + 0.01 and c[:, 2].max() >= z_sec - 0.01]
        sec_pts = np.concatenate(sec) if sec else pts
        for yaw in np.deg2rad(np.arange(-90, 90, 7.5)):
            close_dir = _yaw_quat_rot(yaw) @ np.array([0.0, 1.0, 0.0])
            along = _yaw_quat_rot(yaw) @ np.array([1.0, 0.0, 0.0])
            w_close = np.ptp(pts[:, :2] @ close_dir[:2])
            w_along = np.ptp(pts[:, :2] @ along[:2])
            cands: list[tuple[NDArray[np.float64], float, float]] = []
            pc, pa = sec_pts[:, :2] @ close_dir[:2], sec_pts[:, :2] @ along[:2]
            if np.ptp(pc) < MAX_WIDTH - 0.012:
                xy = (pc.min() + np.ptp(pc) / 2) * close_dir[:2] + (pa.min() + np.ptp(pa) / 2) * along[:2]
                cands.append((np.array([xy[0], xy[1], z_sec]), float(np.ptp(pc)), 0.0))
            if len(per_geom) > 1:  # multi-part objects: one part (a handle, a wall, a body) between the fingers
                for gi, c in enumerate(per_geom):
                    gh = np.ptp(c[:, 2])
                    wc, gc, ga = np.ptp(c[:, :2] @ close_dir[:2]), c[:, :2] @ close_dir[:2], c[:, :2] @ along[:2]
                    if gh < 0.015 or wc > MAX_WIDTH - 0.012 or np.ptp(ga) < self.min_part_depth:
                        continue
                    xy = (gc.min() + wc / 2) * close_dir[:2] + (ga.min() + np.ptp(ga) / 2) * along[:2]
                    z = c[:, 2].max() - min(0.02, gh / 2)
                    p = np.array([xy[0], xy[1], z])
                    own = per_geom_arr[np.arange(len(per_geom)) != gi]
                    cands.append((p, float(wc), 0.01 + self._finger_self_cost(p, yaw, wc, own)))
            if (
                hollow and w_close >= MAX_WIDTH - 0.012
            ):  # wide (bowl, plate, mug): grasp the rim wall across the closing direction
                z = hi[2] - min(0.02, max(0.006, height * 0.4))
                for sgn in (-1.0, 1.0):
                    proj = pts[:, :2] @ close_dir[:2]
                    edge = proj.max() if sgn > 0 else proj.min()
                    mida = (pts[:, :2] @ along[:2]).min() + w_along / 2
                    xy = (edge - sgn * 0.012) * close_dir[:2] + mida * along[:2]
                    cands.append((np.array([xy[0], xy[1], z]), 0.02, 0.02))
            for p, w, extra in cands:
                cost = abs(yaw) * 0.02 + 0.3 * w + extra + self._collision_cost(p, yaw, others)
                cost += self._grasp_cost(p, yaw, center)
                # prefer rim points close to the robot base (reachable, less twisting)
                cost += 0.01 * np.linalg.norm(p[:2] - np.array([-0.66, 0.0]))
                if best is None or cost < best[0]:
                    best = (cost, Grasp(pos=p, yaw=float(yaw), width=float(w)))
        if best is None:  # wide, solid, no graspable part (a box lying flat): pinch its nearest edge
            yaw = 0.0
            close_dir = np.array([0.0, 1.0])
            proj = pts[:, :2] @ close_dir
            edge = proj.min() if abs(proj.min() - s.eef[1]) < abs(proj.max() - s.eef[1]) else proj.max()
            sgn = 1.0 if edge == proj.max() else -1.0
            xy = np.array([center[0], edge - sgn * 0.012])
            best = (0.0, Grasp(pos=np.array([xy[0], xy[1], hi[2] - min(0.02, height / 2)]), yaw=yaw, width=0.02))
        self.grasp_obj_pos = center
        return best[1]

    def _grasp_cost(self, p: NDArray[np.float64], yaw: float, center: NDArray[np.float64]) -> float:
        """Extra cost of grasping at ``p`` / ``yaw`` (object centre ``center``) for this skill's placement."""
        return 0.0

    @staticmethod
    def _collision_cost(p: NDArray[np.float64], yaw: float, others: NDArray[np.float64]) -> float:
        """Overlap of other bodies' collision boxes ``others`` (G, 8, 3) with the hand and the open
        fingers at grasp pose ``p``. Boxes in the eef frame, from LIBERO's Panda collision geoms: hand
        x -0.03..0.04, y +-0.105, z 0.024..0.126; pads +-0.009 in x, travelling along y."""
        if len(others) == 0:
            return 0.0
        local = (others - p) @ _yaw_quat_rot(yaw)
        lo, hi = local.min(1), local.max(1)
        cost = 0.0
        for blo, bhi, wgt in _HAND_BOXES:
            ov = np.clip(np.minimum(hi, bhi) - np.maximum(lo, blo), 0.0, None)
            cost += wgt * float(np.prod(ov, axis=1).sum()) / float(np.prod(bhi - blo))
        return 20.0 * cost

    def _hollow(self, center: NDArray[np.float64], top: float, height: float) -> bool:
        """Open from above (bowl, mug, plate): a ray down the middle meets the object well below its top."""
        mine = set(int(b) for b in self.s.bodies[self.obj])
        hit = self.s.surface_z(center[:2], exclude=set(range(self.s.model.nbody)) - mine, z0=top + 0.05)
        return hit < top - 0.35 * height

    @staticmethod
    def _finger_self_cost(p: NDArray[np.float64], yaw: float, width: float, others: NDArray[np.float64]) -> float:
        """Overlap of the two open finger pads (either side of a grasped part) with the object's other
        parts ``others`` (G, 8, 3)."""
        if len(others) == 0:
            return 0.0
        local = (others - p) @ _yaw_quat_rot(yaw)
        lo, hi = local.min(1), local.max(1)
        cost = 0.0
        for sgn in (-1.0, 1.0):
            y0 = sgn * (width / 2 + 0.012)
            blo, bhi = np.array([-0.011, y0 - 0.01, -0.008]), np.array([0.011, y0 + 0.01, 0.03])
            ov = np.clip(np.minimum(hi, bhi) - np.maximum(lo, blo), 0.0, None)
            cost += 20.0 * float(np.prod(ov, axis=1).sum()) / float(np.prod(bhi - blo))
        return cost

    def _holding(self) -> bool:
        """Fingers not empty, and the object either kept its grasp offset or hangs in the air (an object
        held by a handle swings about it)."""
        s = self.s
        if self.hold_offset is None or s.width < EMPTY_WIDTH:
            return False
        if np.linalg.norm(s.pos(self.obj) - s.eef - self.hold_offset) < self.cfg.hold_tol:
            return True
        lo, hi = s.bounds(self.obj)
        exclude = set(int(b) for b in s.bodies[self.obj]) | s.robot_bodies
        return bool(lo[2] > s.surface_z((lo[:2] + hi[:2]) / 2, exclude) + 0.01)

    def _restart(self) -> None:
        self.retries += 1
        self.place_offset = None
        self.grasp = None
        self.hold_offset = None
        self.phase = "approach"

    # ---------------------------------------------------------------- control
    def act(self) -> NDArray[np.float64] | None:
        s, cfg, x = self.s, self.cfg, self.x
        if self.phase in ("lift", "carry", "lower") and not self._holding():
            self._restart()
        if self.phase in ("approach", "descend") and self.retries > cfg.max_retries:
            return None
        if self.phase in ("approach", "descend") and s.predicate(self.goal):
            return None  # already satisfied (e.g. the failure put it there): nothing to do
        if self.phase == "approach":
            obj_c = (np.add(*s.bounds(self.obj))) / 2
            if self.grasp is None or np.linalg.norm(obj_c - self.grasp_obj_pos) > 0.02:
                self.grasp = self._plan_grasp()
                self.travel_z = max(
                    self.grasp.pos[2] + cfg.hover,
                    travel_height(s, s.eef[:2], self.grasp.pos[:2], 0.08, skip={self.obj}) + 0.05,
                )
            g = self.grasp
            hover = g.pos + np.array([0.0, 0.0, cfg.hover])
            eef = s.eef
            if x.yaw_error(g.yaw) > np.deg2rad(25):  # far from top-down at this yaw: turn in place first
                return x.move(np.array([eef[0], eef[1], max(eef[2], hover[2])]), yaw=g.yaw, grip=OPEN, k=1.0)
            far = np.linalg.norm(eef[:2] - g.pos[:2]) > 0.03
            if far and eef[2] < self.travel_z - 0.03:  # up first, then across at the travel height
                return x.move(np.array([eef[0], eef[1], self.travel_z]), yaw=None, grip=OPEN)
            if far:
                return x.move(np.array([g.pos[0], g.pos[1], self.travel_z]), yaw=g.yaw, grip=OPEN)
            a = x.move(hover, yaw=g.yaw, grip=OPEN)
            if (
                np.linalg.norm(eef[:2] - hover[:2]) < cfg.xy_tol
                and abs(eef[2] - hover[2]) < cfg.z_tol
                and x.yaw_error(g.yaw) < np.deg2rad(cfg.yaw_tol_deg)
                and s.width > min(MAX_WIDTH - 0.005, g.width + 0.025)
            ):
                self.phase = "descend"
            return a
        if self.phase == "descend":
            g = self.grasp
            assert g is not None
            a = x.move(g.pos, yaw=g.yaw, grip=OPEN, k=cfg.k_descend)
            if np.linalg.norm(s.eef - g.pos) < 0.006 or (s.eef[2] < g.pos[2] + 0.03 and x.stalled):
                self.phase = "close"
            return a
        if self.phase == "close":
            g = self.grasp
            assert g is not None
            a = x.move(g.pos, yaw=g.yaw, grip=CLOSE, k=cfg.k_descend)
            if s.width < MAX_WIDTH - 0.01 and s.finger_speed < cfg.finger_settled and x.grip_cmd_held(CLOSE):
                if s.width < EMPTY_WIDTH:  # closed on nothing
                    self._restart()
                else:
                    self.hold_offset = s.pos(self.obj) - s.eef
                    self.lift_bottom = float(s.bounds(self.obj)[0][2])
                    self.lift_z = self._carry_z()
                    self.phase = "lift"
            return a
        if self.phase == "lift":
            target = s.eef.copy()
            target[2] = self.lift_z
            a = x.move(target, yaw=self.grasp.yaw if self.grasp else None, grip=CLOSE, k=self.cfg.k_lift)
            if s.eef[2] > self.lift_z - 0.015:
                self.phase = "carry"
            elif self.carry_above is not None and s.bounds(self.obj)[0][2] > self.lift_bottom + self.carry_above:
                self.phase = "carry"  # carry on rising toward lift_z while moving across
            return a
        if self.phase in ("carry", "lower"):
            xy, surf = self._target_point()
            obj_lo, _ = s.bounds(self.obj)
            bottom_below_eef = s.eef[2] - obj_lo[2]
            err_xy = xy - s.pos(self.obj)[:2]
            if self.phase == "carry":
                target = np.array([*(s.eef[:2] + err_xy), self.lift_z])
                a = x.move(target, yaw=None, grip=CLOSE)
                near = np.linalg.norm(err_xy) < 0.01 or (x.stalled and np.linalg.norm(err_xy) < 0.02)
                if near and abs(s.eef[2] - self.lift_z) < 0.03:
                    self.phase = "lower"
                return a
            place_z = surf + (self.drop_gap if self.drop_gap is not None else cfg.drop_gap) + bottom_below_eef
            target = np.array([*(s.eef[:2] + err_xy), place_z])
            a = x.move(target, yaw=None, grip=CLOSE, k=cfg.k_descend)
            if (
                abs(s.eef[2] - place_z) < 0.008
                or (x.stalled and s.eef[2] < place_z + 0.15)  # resting on something (a rim, a wall): drop
                or (self.goal[0].lower() == "in" and s.predicate(self.goal))
            ):
                self.phase = "release"
            return a
        if self.phase == "release":
            a = x.hold(grip=OPEN)
            g, opened = self.grasp, x.grip_cmd_held(OPEN)
            assert g is not None
            past_rim = self.release_margin is not None and s.width > g.width + self.release_margin
            if (opened and past_rim) or s.width > MAX_WIDTH - 0.01 or (s.finger_speed < cfg.finger_settled and opened):
                self.retreat_z = s.eef[2] + self.retreat_height
                self.phase = "retreat"
            return a
        if self.phase == "retreat":
            target = s.eef.copy()
            target[2] = self.retreat_z
            a = x.move(target, yaw=None, grip=OPEN)
            if s.eef[2] > self.retreat_z - 0.02:
                if s.predicate(self.goal):
                    return None
                self._restart()
            return a
        raise AssertionError(self.phase)

    def _carry_z(self) -> float:
        """Eef height that keeps the held object's bottom ``clearance`` above everything on its way."""
        s = self.s
        obj_lo, _ = s.bounds(self.obj)
        bottom_below_eef = s.eef[2] - obj_lo[2]
        xy, surf = self._target_point()
        lo, hi = s.bounds(self.obj)
        radius = 0.5 * float(np.max(hi[:2] - lo[:2])) + 0.02
        start = s.pos(self.obj)[:2]
        tallest = max(surf, travel_height(s, start, xy, radius, skip={self.obj}))
        # the hand (its box starts 2.4 cm above the eef, +-10.5 cm long) must clear fixtures too
        offset = s.eef[:2] - s.pos(self.obj)[:2]
        hand_top = travel_height(s, s.eef[:2], xy + offset, 0.11, skip={self.obj})
        clearance = self.cfg.clearance if self.clearance is None else self.clearance
        return float(max(tallest + clearance + bottom_below_eef, hand_top + 0.01 - 0.024))


ROBOT_BASE_XY = np.array([-0.66, 0.0])  # LIBERO's Panda base in every scene


def toward_base(p: NDArray[np.float64]) -> NDArray[np.float64]:
    """Unit horizontal vector from ``p`` toward the robot base."""
    v = np.zeros(3)
    v[:2] = ROBOT_BASE_XY - p[:2]
    return v / max(float(np.linalg.norm(v)), 1e-6)


def travel_height(scene: Scene, a: NDArray[np.float64], b: NDArray[np.float64], radius: float, skip: set[str]) -> float:
    """Highest collision surface under the xy path ``a`` -> ``b`` widened by ``radius`` (ray casts)."""
    exclude = set(scene.robot_bodies)
    for n in skip:
        exclude |= set(int(v) for v in scene.bodies.get(n, []))
    d = b - a
    n = np.array([-d[1], d[0]]) / max(float(np.linalg.norm(d)), 1e-6)
    along = d / max(float(np.linalg.norm(d)), 1e-6)
    top = 0.0
    for t in np.linspace(0.0, 1.0, max(2, int(np.linalg.norm(d) / 0.02) + 1)):
        for off in (-radius, -radius / 2, 0.0, radius / 2, radius):
            for ext in (-radius, 0.0, radius) if t in (0.0, 1.0) else (0.0,):
                p = a + t * d + off * n + ext * along
                top = max(top, scene.surface_z(p, exclude))
    return top


def _segment_box_dist(
    a: NDArray[np.float64], b: NDArray[np.float64], lo: NDArray[np.float64], hi: NDArray[np.float64]
) -> float:
    """Smallest distance between segment ``a``-``b`` and the 2-D box ``[lo, hi]`` (sampled)."""
    pts = a + np.linspace(0.0, 1.0, 21)[:, None] * (b - a)
    d = np.maximum(0.0, np.maximum(lo - pts, pts - hi))
    return float(np.min(np.linalg.norm(d, axis=1)))


def pitched(approach: NDArray[np.float64], closing: NDArray[np.float64]) -> NDArray[np.float64]:
    """World rotation taking the reset (top-down) gripper to fingers along ``approach``, closing along
    ``closing`` (unit, orthogonal): it maps world -z -> approach and world y -> closing."""
    a = approach / np.linalg.norm(approach)
    c = closing - a * (closing @ a)
    c /= np.linalg.norm(c)
    # columns: images of e_x, e_y, e_z (e_x = e_y x e_z); of +-closing, the smaller rotation
    cands = [np.stack([np.cross(cc, -a), cc, -a], axis=1) for cc in (c, -c)]
    return min(cands, key=lambda r: -np.trace(r))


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


def _fixture_joint(scene: Scene, region: str) -> str:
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
        super().__init__(expert, goal, joint or _fixture_joint(expert.scene, goal[1]))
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
            cdir = _yaw_quat_rot(yaw)[:2, 1]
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
        super().__init__(expert, goal, _fixture_joint(expert.scene, goal[1]))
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
        yaw = _wrap(float(np.arctan2(d[1], d[0])) - np.pi / 2)  # closing axis along the door: hand parallel to it
        yaw = _wrap(yaw + np.pi) if abs(yaw) > np.pi / 2 else yaw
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


def _make_close(expert: ScriptedExpert, goal: list[str]) -> Skill:
    joint = _fixture_joint(expert.scene, goal[1])
    kind = expert.scene.model.jnt_type[expert.scene.model.joint(joint).id]
    return Drawer(expert, goal, joint) if kind == mujoco.mjtJoint.mjJNT_SLIDE else Door(expert, goal)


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
                self.yaw = min(
                    (0.0, np.pi / 2, np.pi / 4, -np.pi / 4), key=lambda y: PickPlace._collision_cost(p, y, others)
                )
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


def _make_on(expert: ScriptedExpert, goal: list[str]) -> Skill:
    """Pick and place, or push a flat wide object (a plate) to a region of the table."""
    s = expert.scene
    obj, target = goal[1], goal[2]
    if target not in s.bodies and obj in s.bodies:
        pts = s.corners(obj)
        flat = np.ptp(pts[:, 2]) < 0.035
        widths = [np.ptp(pts[:, :2] @ _yaw_quat_rot(y)[:2, 1]) for y in np.deg2rad(np.arange(0, 180, 7.5))]
        on_table = s.model.site_bodyid[s.model.site(target).id] == 0 or "table" in target
        if flat and min(widths) >= MAX_WIDTH - 0.012 and on_table:
            return Push(expert, goal)
    return PickPlace(expert, goal)


SKILLS: dict[str, Any] = {
    "on": _make_on,
    "in": PickPlace,
    "open": lambda x, g: Drawer(x, g),
    "close": _make_close,
    "turnon": TurnKnob,
    "turnoff": TurnKnob,
}


class ScriptedExpert:
    """Privileged expert policy bound to a B2FF LIBERO env (``gym.make(...)`` or the unwrapped env).

    ``reset()`` after each ``env.reset()``; ``act(obs)`` returns a (7,) float32 action. It reads the
    sim through ``env.unwrapped.raw_env`` (privileged), so ``obs`` is only accepted for API symmetry.
    """

    def __init__(
        self,
        env: Any,
        config: ExpertConfig | None = None,
        *,
        home_pose: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None,
    ) -> None:
        """``home_pose`` = (eef position, eef rotation) of the episode's reset, the frame every rotation
        target is anchored to (default: the pose at construction). Pass the episode's (``home_pose`` of an
        expert made right after ``env.reset``) when taking over mid-episode: anchoring to a rotated
        mid-episode pose offsets every rotation target and can jam the wrist."""
        self.env = env
        self.cfg = config or ExpertConfig()
        self._home_pose = home_pose
        self.scene: Scene | None = None
        self._raw_id: int | None = None
        self.skill: Skill | None = None
        self.reset()

    # ---------------------------------------------------------------- policy API
    def reset(self) -> None:
        raw = getattr(self.env, "unwrapped", self.env).raw_env
        if raw is None:
            return
        if id(raw) != self._raw_id:
            self.scene = Scene(raw)
            self._raw_id = id(raw)
        assert self.scene is not None
        self.goals = plan_goals(self.scene.e.parsed_problem["goal_state"])
        self.skill = None
        self.last_eef = self.scene.eef
        self.speed = 1.0
        self.stall_steps = 0
        self.grip_cmd = OPEN
        self.grip_cmd_steps = 0
        self.base_rot = self.scene.eef_rot
        self.home = self.scene.eef  # the reset pose: comfortable, far from the stretched-arm singularity
        if self._home_pose is not None:
            self.home, self.base_rot = (np.array(v, dtype=np.float64) for v in self._home_pose)

    @property
    def home_pose(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(home eef position, anchor rotation): pass to a takeover expert of the same episode."""
        return self.home.copy(), self.base_rot.copy()

    def act(self, obs: Any = None) -> NDArray[np.float32]:
        raw = getattr(self.env, "unwrapped", self.env).raw_env
        if self.scene is None or id(raw) != self._raw_id:
            self.reset()
        s = self.scene
        assert s is not None
        eef = s.eef
        self.speed = float(np.linalg.norm(eef - self.last_eef))
        self.stall_steps = self.stall_steps + 1 if self.speed < self.cfg.stall_speed else 0
        self.last_eef = eef
        a = None
        for _ in range(len(self.goals) + 1):
            if self.skill is None:
                goal = next((g for g in self.goals if not s.predicate(g)), None)
                if goal is None:
                    a = self.hold(grip=OPEN)
                    break
                pre = precondition(s, goal)
                if pre is not None and not s.predicate(pre):
                    goal = pre
                self.skill = make_skill(self, goal)
            a = self.skill.act()
            if a is not None:
                break
            if self.skill.retries > self.cfg.max_retries:
                self.goals = [g for g in self.goals if g is not self.skill.goal] + [self.skill.goal]
            self.skill = None
        if a is None:
            a = self.hold(grip=OPEN)
        g = float(a[6])
        self.grip_cmd_steps = self.grip_cmd_steps + 1 if g == self.grip_cmd else 1
        self.grip_cmd = g
        return np.asarray(a, dtype=np.float32)

    @property
    def phase(self) -> str:
        return "idle" if self.skill is None else f"{self.skill.name}:{self.skill.phase}"

    # ---------------------------------------------------------------- primitives
    @property
    def stalled(self) -> bool:
        """The eef has not moved for 3 steps (a contact holds it; a single slow step is a turnaround)."""
        return self.stall_steps >= 3

    def grip_cmd_held(self, cmd: float) -> bool:
        """The last action(s) already commanded ``cmd`` (the fingers have begun to move)."""
        return self.grip_cmd == cmd and self.grip_cmd_steps >= 2

    def yaw_error(self, yaw: float) -> float:
        return float(np.linalg.norm(_rotvec(self._rot_target(yaw) @ self.scene.eef_rot.T)))

    def _rot_target(self, yaw: float | None) -> NDArray[np.float64]:
        if yaw is None:  # keep the current yaw, but stay top-down
            yaw = self.current_yaw()
        return _yaw_quat_rot(yaw) @ self.base_rot

    def current_yaw(self) -> float:
        """Yaw of the gripper about world z relative to its reset pose (0: fingers close along y)."""
        v = self.scene.eef_rot @ self.base_rot.T @ np.array([1.0, 0.0, 0.0])
        return float(np.arctan2(v[1], v[0]))

    def move(
        self,
        target: NDArray[np.float64],
        *,
        yaw: float | None = None,
        grip: float,
        k: float | None = None,
        rot: NDArray[np.float64] | None = None,
    ) -> NDArray[np.float64]:
        """P-control toward ``target`` (world, m) and a top-down ``yaw`` -- or the world rotation
        ``rot`` applied to the reset pose (``pitched``); ``grip`` is the gripper command."""
        k = self.cfg.k_pos if k is None else k
        a = np.zeros(7)
        a[:3] = np.clip(k * (target - self.scene.eef) / 0.05, -1.0, 1.0)
        r_target = self._rot_target(yaw) if rot is None else rot @ self.base_rot
        err = _rotvec(r_target @ self.scene.eef_rot.T)
        a[3:6] = np.clip(self.cfg.k_rot * err / 0.5, -1.0, 1.0)
        a[6] = grip
        return a

    def rot_error(self, rot: NDArray[np.float64]) -> float:
        return float(np.linalg.norm(_rotvec(rot @ self.base_rot @ self.scene.eef_rot.T)))

    def hold(self, *, grip: float) -> NDArray[np.float64]:
        return self.move(self.scene.eef, yaw=None, grip=grip)


def plan_goals(goal_state: list[list[str]]) -> list[list[str]]:
    """Order the BDDL goal predicates into sub-goals: open before filling, fill before closing."""
    goals = [list(g) for g in goal_state]
    order = {"open": 0, "turnon": 2, "close": 3, "turnoff": 3}
    return sorted(goals, key=lambda g: order.get(g[0].lower(), 1))


def in_drawer_path(scene: Scene, obj: str, joint: str) -> bool:
    """``obj``'s footprint overlaps where the drawer will be when open (a top-down grasp of it is then
    blocked by the drawer above it)."""
    lo, hi = scene.drawer_sweep(joint)
    olo, ohi = scene.bounds(obj)
    return bool(np.all(olo[:2] < hi + 0.01) and np.all(ohi[:2] > lo - 0.01))


def precondition(scene: Scene, goal: list[str]) -> list[str] | None:
    """A sub-goal that must hold first: putting something in a drawer needs the drawer open, and before
    opening it the objects in its way moved aside."""
    if goal[0].lower() == "in" and goal[2].endswith("_region"):
        cand = goal[2].replace("_region", "_level")
        if mujoco.mj_name2id(scene.model, mujoco.mjtObj.mjOBJ_JOINT, cand) >= 0:
            opened = ["open", goal[2]]
            if not scene.predicate(opened):
                # the object to put in, if the open drawer will hang over it (no top-down grasp then);
                # any other object only if it is tall enough to block the drawer itself
                body = scene.model.jnt_bodyid[scene.model.joint(cand).id]
                bottom = min(
                    scene.geom_corners(g)[:, 2].min()
                    for g in range(scene.model.ngeom)
                    if scene.model.geom_bodyid[g] == body and scene.model.geom_contype[g]
                )
                for n in [goal[1]] + [o for o in scene.e.objects_dict if o != goal[1]]:
                    blocks = n == goal[1] or scene.bounds(n)[1][2] > bottom - 0.005
                    if n in scene.bodies and blocks and in_drawer_path(scene, n, cand):
                        return ["clear", n, cand]
            return opened
    return None


class Relocate(PickPlace):
    """Expert-only sub-goal ``["clear", obj, joint]``: move ``obj`` to a free table spot out of a drawer's way."""

    name = "relocate"
    drop_gap = 0.04  # set down anywhere out of the way: a higher release saves the slow last centimetres
    # a short hop across the table, and the drawer still to open in a 300-step episode: lower, rising while
    # moving across, away as soon as the fingers clear the rim (18 fewer steps on Goal task 3, inits 0-9)
    clearance = 0.02
    carry_above = 0.015
    release_margin = 0.02
    retreat_height = 0.04
    spot_room = 0.012  # m: room from the other bodies up to which a spot scores better (beyond it nearness wins)

    def __init__(self, expert: ScriptedExpert, goal: list[str]) -> None:
        super().__init__(expert, goal)
        self.spot: NDArray[np.float64] | None = None

    def _target_point(self) -> tuple[NDArray[np.float64], float]:
        s = self.s
        if self.spot is None:
            self.spot = self._choose_spot()
        exclude = set(int(b) for b in s.bodies[self.obj]) | s.robot_bodies
        return self.spot, s.surface_z(self.spot, exclude)

    def _choose_spot(self) -> NDArray[np.float64]:
        """The nearest table point (within easy top-down reach) where the object's footprint keeps 1.5 cm
        from the drawer's sweep and a few millimetres from every other body. Nearest, not roomiest: the
        next to a drawer are often a couple of centimetres wide, and the nearest one is much the same
        spot in every episode (a policy trained on the demos finds the object there again)."""
        s = self.s
        lo, hi = s.bounds(self.obj)
        c, r = (lo[:2] + hi[:2]) / 2, 0.5 * float(np.max(hi[:2] - lo[:2]))
        sweep = s.drawer_sweep(self.goal[2])
        boxes = [sweep] + [tuple(b[:2] for b in s.bounds(n)) for n in s.bodies if n != self.obj]
        excl = s.robot_bodies | set(int(b) for b in s.bodies[self.obj])
        table = float(lo[2])
        # the hand at the release pose must be clear too (a rim grasp holds the hand 10 cm to one side)
        g = self.grasp
        off = (g.pos - self.grasp_obj_pos) if g is not None else np.array([0.0, 0.0, hi[2] - lo[2]])
        off[2] = (g.pos[2] - lo[2] if g is not None else off[2]) + (self.drop_gap or 0.0)
        yaw = g.yaw if g is not None else 0.0
        others = [s.geom_corners(k) for n in s.bodies if n != self.obj for k in s.geoms[n]]
        # and clear of the open drawer, where it will be when the object is picked up again
        m, jb = s.model, s.model.jnt_bodyid[s.model.joint(self.goal[2]).id]
        z = [s.geom_corners(k)[:, 2] for k in range(m.ngeom) if m.geom_bodyid[k] == jb and m.geom_contype[k]]
        zlo, zhi = min(v.min() for v in z), max(v.max() for v in z)
        box_lo, box_hi = np.array([*sweep[0], zlo]), np.array([*sweep[1], zhi])
        others.append(box_lo + (box_hi - box_lo) * (_SIGNS + 1) / 2)
        others = np.array(others)
        best, best_score = None, -np.inf
        # a 1 cm grid: the free spots next to a drawer can be a couple of centimetres wide
        gx, gy = np.meshgrid(np.arange(-0.35, 0.151, 0.01), np.arange(-0.3, 0.301, 0.01), indexing="ij")
        grid = np.stack([gx.ravel(), gy.ravel()], axis=1)
        # the footprint's clearance from each box (the sweep first), per grid point
        gaps = np.stack(
            [np.linalg.norm(np.maximum(0.0, np.maximum(b_lo - grid, grid - b_hi)), axis=1) - r for b_lo, b_hi in boxes]
        )
        sweep_gap, other_gap = gaps[0], gaps[1:].min(axis=0) if len(gaps) > 1 else np.ones(len(grid))
        # within easy reach (farther out the arm reaches the drawer with its elbow straight and jams); clear
        # of the sweep with room for a placement error (the `clear` predicate keeps 1 cm); near other
        # objects a few millimetres will do
        ok = (np.linalg.norm(grid - ROBOT_BASE_XY, axis=1) <= 0.62) & (sweep_gap >= 0.015) & (other_gap >= 0.004)
        for i in np.flatnonzero(ok):
            p = grid[i]
            if abs(s.surface_z(p, excl) - table) > 0.01:
                continue
            hand = self._collision_cost(np.array([*(p + off[:2]), table + off[2]]), yaw, others)
            if hand > 0.02:
                continue
            # it is picked up again from here: stay near (the nearest spot is the same one every episode)
            room = min(float(other_gap[i]), self.spot_room) + min(float(sweep_gap[i]), 0.025)
            score = room - 0.1 * float(np.linalg.norm(p - c)) - hand
            if score > best_score:
                best, best_score = p, score
        if best is None:
            raise ValueError(f"no free table spot to move {self.obj} out of the way of {self.goal[2]}")
        return best


SKILLS["clear"] = Relocate


def ray(scene: Scene, start: NDArray[np.float64], direction: NDArray[np.float64], exclude: set[int]) -> float:
    """Distance from ``start`` along unit ``direction`` to the first geom not of a body in ``exclude``
    (inf when nothing is hit)."""
    gid = np.zeros(1, dtype=np.int32)
    travelled, p = 0.0, np.asarray(start, float)
    for _ in range(60):
        dist = mujoco.mj_ray(scene.model, scene.data, p, direction, None, 1, -1, gid)
        if dist < 0:
            return float("inf")
        if int(scene.model.geom_bodyid[int(gid[0])]) not in exclude:
            return travelled + dist
        travelled += dist + 1e-4
        p = p + direction * (dist + 1e-4)
    return travelled


def enclosed(scene: Scene, region: str) -> bool:
    """The region's own fixture has a roof over the region's site (a microwave): the object must go in
    from the side. Other bodies do not count (an object already in a basket is no roof)."""
    m = scene.model
    owner = int(m.body_rootid[m.site_bodyid[m.site(region).id]])
    own = {b for b in range(m.nbody) if int(m.body_rootid[b]) == owner}
    c = scene.site(region)
    return scene.surface_z(c[:2], set(range(m.nbody)) - own) > c[2] + 0.02


class Insert(PickPlace):
    """``In`` a region under a roof (the microwave): grasp the object at its rear (a mug by its handle),
    carry it to a staging point in front of the opening, slide it in along the opening's normal just
    deep enough to be inside the region, set it down, and retreat. The hand stays outside the box."""

    name = "insert"
    min_part_depth = 0.008  # a mug handle's outer bar (9 mm) is the grasp that keeps the hand outside

    def __init__(self, expert: ScriptedExpert, goal: list[str]) -> None:
        super().__init__(expert, goal)
        s = self.s
        self.excl = set(int(b) for b in s.bodies[self.obj]) | s.robot_bodies
        site = s.site(self.target)
        # the opening: the horizontal direction from the region's centre that meets a wall latest (or
        # never); n points into the box
        best, n = -1.0, np.array([0.0, 1.0, 0.0])
        for ang in np.deg2rad(np.arange(0, 360, 45)):
            d = np.array([np.cos(ang), np.sin(ang), 0.0])
            free = ray(s, site, d, self.excl)
            if free > best:
                best, n = free, -d
        self.n = n
        self.floor = s.surface_z(site[:2], self.excl, z0=site[2])
        sid = s.model.site(self.target).id
        half = np.abs(s.data.site_xmat[sid].reshape(3, 3) @ s.model.site_size[sid])
        # final object position: inside the region by 1.5 cm along n (the region tests the object's origin)
        depth = float(np.abs(half) @ np.abs(n))
        self.final = site.copy()
        self.final[:2] = site[:2] - n[:2] * (depth - 0.015)
        # the box's collision geoms (for the hand's final pose)
        sb = int(s.model.site_bodyid[sid])
        owner = next(k for k, bs in s.bodies.items() if sb in set(int(b) for b in bs))
        self.fixture = np.array([s.geom_corners(g) for g in s.geoms[owner]])
        # the opening's face: where the roof ends, walking out from the region's centre along -n
        t = 0.0
        while t < 0.4 and s.surface_z(site[:2] - n[:2] * t, self.excl) > site[2] + 0.02:
            t += 0.005
        self.face = float(site[:2] @ n[:2]) - t

    def _grasp_cost(self, p: NDArray[np.float64], yaw: float, center: NDArray[np.float64]) -> float:
        # the hand where it will be once the object is in: it must not touch the box
        final_eef = p + (self.final - self.s.pos(self.obj))
        final_eef[2] = p[2] + (self.floor + 0.01 - self.s.bounds(self.obj)[0][2])
        return self._collision_cost(final_eef, yaw, self.fixture) + 0.5 * float((p - center)[:2] @ self.n[:2])

    def _stage(self) -> NDArray[np.float64]:
        """Object position in front of the opening, 3 cm short of it along n."""
        lo, hi = self.s.bounds(self.obj)
        ahead = float(np.max(self.s.corners(self.obj)[:, :2] @ self.n[:2]) - self.s.pos(self.obj)[:2] @ self.n[:2])
        st = self.final.copy()
        st[:2] = self.final[:2] + self.n[:2] * ((self.face - 0.03 - ahead) - self.final[:2] @ self.n[:2])
        return st

    def _carry_z(self) -> float:
        s = self.s
        obj_lo, hi = s.bounds(self.obj)
        below = s.eef[2] - obj_lo[2]
        st = self._stage()
        radius = 0.5 * float(np.max(hi[:2] - obj_lo[:2])) + 0.02
        tallest = travel_height(s, s.pos(self.obj)[:2], st[:2], radius, skip={self.obj})
        offset = s.eef[:2] - s.pos(self.obj)[:2]
        hand_top = travel_height(s, s.eef[:2], st[:2] + offset, 0.11, skip={self.obj})
        slide = self.floor + 0.02 + below  # the object's bottom 2 cm over the box's floor while sliding in
        return float(max(tallest + self.cfg.clearance + below, hand_top + 0.01 - 0.024, slide))

    def act(self) -> NDArray[np.float64] | None:
        s, x = self.s, self.x
        if self.phase not in ("carry", "insert", "lower"):
            return super().act()
        if not self._holding():
            self._restart()
            return super().act()
        obj = s.pos(self.obj)
        below = s.eef[2] - s.bounds(self.obj)[0][2]
        if self.phase == "carry":  # to the staging point, at the height it slides in
            err = self._stage()[:2] - obj[:2]
            a = x.move(np.array([*(s.eef[:2] + err), self.lift_z]), yaw=None, grip=CLOSE)
            if np.linalg.norm(err) < 0.01 and abs(s.eef[2] - self.lift_z) < 0.015:
                self.slide_z = self.floor + 0.02 + below
                self.phase = "insert"
            return a
        if self.phase == "insert":  # down to the sliding height, then straight in along n
            err = self.final[:2] - obj[:2]
            target = np.array([*(s.eef[:2] + err), self.slide_z])
            if abs(s.eef[2] - self.slide_z) > 0.015:
                target[:2] = s.eef[:2]
            a = x.move(target, yaw=None, grip=CLOSE)
            if np.linalg.norm(err) < 0.01 or (x.stalled and s.predicate(self.goal)):
                self.phase = "lower"
            return a
        place_z = self.floor + 0.008 + below
        a = x.move(np.array([s.eef[0], s.eef[1], place_z]), yaw=None, grip=CLOSE, k=self.cfg.k_descend)
        if abs(s.eef[2] - place_z) < 0.008 or x.stalled:
            self.phase = "release"
        return a


def _make_in(expert: ScriptedExpert, goal: list[str]) -> Skill:
    s = expert.scene
    drawer = mujoco.mj_name2id(s.model, mujoco.mjtObj.mjOBJ_JOINT, goal[2].replace("_region", "_level")) >= 0
    if goal[2] in s.e.object_sites_dict and goal[1] in s.bodies and not drawer:  # a drawer is opened first
        if enclosed(s, goal[2]):
            return Insert(expert, goal)
    return PickPlace(expert, goal)


SKILLS["in"] = _make_in


def make_skill(expert: ScriptedExpert, goal: list[str]) -> Skill:
    kind = goal[0].lower()
    if kind not in SKILLS:
        raise ValueError(f"no expert skill for goal predicate {goal!r}; known: {', '.join(SKILLS)}")
    return SKILLS[kind](expert, goal)


def run_expert_episode(
    env: Any,
    options: dict[str, Any],
    *,
    config: ExpertConfig | None = None,
    seed: int = 0,
) -> dict[str, Any]:
    """Reset ``env`` (a B2FF LIBERO env, single-step actions) with ``options`` and let the expert act
    until the episode ends. Returns success, policy steps and the last phase."""
    obs, info = env.reset(seed=seed, options=options)
    expert = ScriptedExpert(env, config)
    steps, term, trunc = 0, False, False
    while not (term or trunc):
        obs, _, term, trunc, info = env.step(expert.act(obs))
        steps += 1
    return {"success": bool(term), "steps": steps, "phase": expert.phase, "info": info}
