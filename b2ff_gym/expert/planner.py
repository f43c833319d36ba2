"""The scripted expert's planner: the BDDL goal ordered into sub-goals, one skill per sub-goal from one
table, and the closed-loop policy that runs them."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import mujoco
import numpy as np
from numpy.typing import NDArray

from b2ff_gym.expert.scene import MAX_WIDTH, OPEN, Scene, enclosed, in_drawer_path, rotvec, yaw_rot
from b2ff_gym.expert.skills import Door, Drawer, Insert, PickPlace, Push, Relocate, Skill, TurnKnob, fixture_joint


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


class ScriptedExpert:
    """Privileged expert policy bound to a B2FF LIBERO env (``gym.make(...)`` or the unwrapped env).

    ``reset()`` after each ``env.reset()``; ``act(obs)`` returns a (7,) float32 action. It reads the
    sim through ``env.unwrapped.raw_env`` (privileged), so ``obs`` is only accepted for API symmetry.

    Closed-loop: every ``act`` re-reads the sim (object poses, finger width, articulation angles), and
    every phase change is triggered by the state (pose reached, fingers settled, object lifted), never by
    a step counter -- so the expert also finishes a task from any mid-episode state, e.g. right after an
    injected failure, and its actions are a function of the observation a learned policy could imitate.
    Paper Sec. 4.1 defines a *recoverable* failure as one after which the task stays feasible; this
    expert completing the task from the perturbed state is our checkable version of that.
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
        return float(np.linalg.norm(rotvec(self._rot_target(yaw) @ self.scene.eef_rot.T)))

    def _rot_target(self, yaw: float | None) -> NDArray[np.float64]:
        if yaw is None:  # keep the current yaw, but stay top-down
            yaw = self.current_yaw()
        return yaw_rot(yaw) @ self.base_rot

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
        err = rotvec(r_target @ self.scene.eef_rot.T)
        a[3:6] = np.clip(self.cfg.k_rot * err / 0.5, -1.0, 1.0)
        a[6] = grip
        return a

    def rot_error(self, rot: NDArray[np.float64]) -> float:
        return float(np.linalg.norm(rotvec(rot @ self.base_rot @ self.scene.eef_rot.T)))

    def hold(self, *, grip: float) -> NDArray[np.float64]:
        return self.move(self.scene.eef, yaw=None, grip=grip)


def plan_goals(goal_state: list[list[str]]) -> list[list[str]]:
    """Order the BDDL goal predicates into sub-goals: open before filling, fill before closing."""
    goals = [list(g) for g in goal_state]
    order = {"open": 0, "turnon": 2, "close": 3, "turnoff": 3}
    return sorted(goals, key=lambda g: order.get(g[0].lower(), 1))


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


def _make_on(expert: ScriptedExpert, goal: list[str]) -> Skill:
    """Pick and place, or push a flat wide object (a plate) to a region of the table."""
    s = expert.scene
    obj, target = goal[1], goal[2]
    if target not in s.bodies and obj in s.bodies:
        pts = s.corners(obj)
        flat = np.ptp(pts[:, 2]) < 0.035
        widths = [np.ptp(pts[:, :2] @ yaw_rot(y)[:2, 1]) for y in np.deg2rad(np.arange(0, 180, 7.5))]
        on_table = s.model.site_bodyid[s.model.site(target).id] == 0 or "table" in target
        if flat and min(widths) >= MAX_WIDTH - 0.012 and on_table:
            return Push(expert, goal)
    return PickPlace(expert, goal)


def _make_in(expert: ScriptedExpert, goal: list[str]) -> Skill:
    s = expert.scene
    drawer = mujoco.mj_name2id(s.model, mujoco.mjtObj.mjOBJ_JOINT, goal[2].replace("_region", "_level")) >= 0
    if goal[2] in s.e.object_sites_dict and goal[1] in s.bodies and not drawer:  # a drawer is opened first
        if enclosed(s, goal[2]):
            return Insert(expert, goal)
    return PickPlace(expert, goal)


def _make_close(expert: ScriptedExpert, goal: list[str]) -> Skill:
    joint = fixture_joint(expert.scene, goal[1])
    kind = expert.scene.model.jnt_type[expert.scene.model.joint(joint).id]
    return Drawer(expert, goal, joint) if kind == mujoco.mjtJoint.mjJNT_SLIDE else Door(expert, goal)


# One skill factory per BDDL goal predicate (and the expert-only ``clear`` sub-goal of ``precondition``).
SKILLS: dict[str, Callable[[ScriptedExpert, list[str]], Skill]] = {
    "on": _make_on,
    "in": _make_in,
    "open": Drawer,
    "close": _make_close,
    "turnon": TurnKnob,
    "turnoff": TurnKnob,
    "clear": Relocate,
}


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
