"""Privileged scene geometry for the scripted expert: the eef and fingers, object footprints, surfaces,
ray casts and the rotation helpers its primitives share."""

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


_HAND_BOXES = (
    (np.array([-0.035, -0.11, 0.02]), np.array([0.045, 0.11, 0.14]), 1.0),  # hand
    (np.array([-0.012, -0.05, -0.008]), np.array([0.012, 0.05, 0.03]), 4.0),  # open fingers
)
CORNER_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)


def yaw_rot(yaw: float) -> NDArray[np.float64]:
    """(3, 3) rotation by ``yaw`` about world z."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotvec(r: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rotation vector of a 3x3 rotation matrix."""
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, r.reshape(-1))
    v = np.zeros(3)
    mujoco.mju_quat2Vel(v, q, 1.0)
    return v


def wrap_angle(a: float) -> float:
    """``a`` wrapped into [-pi, pi)."""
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
        local = aabb[:3] + CORNER_SIGNS * aabb[3:]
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


def in_drawer_path(scene: Scene, obj: str, joint: str) -> bool:
    """``obj``'s footprint overlaps where the drawer will be when open (a top-down grasp of it is then
    blocked by the drawer above it)."""
    lo, hi = scene.drawer_sweep(joint)
    olo, ohi = scene.bounds(obj)
    return bool(np.all(olo[:2] < hi + 0.01) and np.all(ohi[:2] > lo - 0.01))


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


def hand_collision_cost(p: NDArray[np.float64], yaw: float, others: NDArray[np.float64]) -> float:
    """Overlap of other bodies' collision boxes ``others`` (G, 8, 3) with the hand and the open
    fingers at grasp pose ``p``. Boxes in the eef frame, from LIBERO's Panda collision geoms: hand
    x -0.03..0.04, y +-0.105, z 0.024..0.126; pads +-0.009 in x, travelling along y."""
    if len(others) == 0:
        return 0.0
    local = (others - p) @ yaw_rot(yaw)
    lo, hi = local.min(1), local.max(1)
    cost = 0.0
    for blo, bhi, wgt in _HAND_BOXES:
        ov = np.clip(np.minimum(hi, bhi) - np.maximum(lo, blo), 0.0, None)
        cost += wgt * float(np.prod(ov, axis=1).sum()) / float(np.prod(bhi - blo))
    return 20.0 * cost
