"""Pick-and-place skills of the scripted expert: ``On`` / ``In`` goals by a top-down grasp, the
relocation of an object out of a drawer's way, and the side insertion under a roof (a microwave)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import mujoco
import numpy as np
from numpy.typing import NDArray

from b2ff_gym.expert.scene import (
    CLOSE,
    CORNER_SIGNS,
    EMPTY_WIDTH,
    MAX_WIDTH,
    OPEN,
    ROBOT_BASE_XY,
    Grasp,
    hand_collision_cost,
    ray,
    travel_height,
    yaw_rot,
)
from b2ff_gym.expert.skills.base import Skill

if TYPE_CHECKING:
    from b2ff_gym.expert.planner import ScriptedExpert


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
            close_dir = yaw_rot(yaw) @ np.array([0.0, 1.0, 0.0])
            along = yaw_rot(yaw) @ np.array([1.0, 0.0, 0.0])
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
                cost = abs(yaw) * 0.02 + 0.3 * w + extra + hand_collision_cost(p, yaw, others)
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
        local = (others - p) @ yaw_rot(yaw)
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
        others.append(box_lo + (box_hi - box_lo) * (CORNER_SIGNS + 1) / 2)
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
            hand = hand_collision_cost(np.array([*(p + off[:2]), table + off[2]]), yaw, others)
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
        return hand_collision_cost(final_eef, yaw, self.fixture) + 0.5 * float((p - center)[:2] @ self.n[:2])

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
