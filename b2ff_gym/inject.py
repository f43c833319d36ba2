"""Failure injection (paper App. E): one perturbation applied to a ``B2FFLiberoEnv`` mid-episode, and the
guard that rejects one that interpenetrates another body, leaves the table workspace or the agentview
camera's view, or goes out of the arm's reach (the guard's checks read a raw robosuite env)."""

from __future__ import annotations

import copy
import math
from typing import TYPE_CHECKING, Any

import mujoco
import numpy as np

from b2ff_gym import snapshot
from b2ff_gym.failures import FAILURE_BINS, FailureSpec, in_bin

if TYPE_CHECKING:
    from b2ff_gym.env import B2FFLiberoEnv

PENETRATION_TOL = 0.003  # m; resting contacts in LIBERO scenes sit at ~-1 mm
REACH_RADIUS = 0.85  # m from the robot base in XY (Panda reach ~0.855 m)
MIN_BASE_DX = 0.25  # m in front of the robot base (nothing reachable top-down beneath the arm)
VIEW_MARGIN = 0.06  # fraction of the image kept as a border
TABLE_MARGIN = 0.03  # m from the table edge
INJECT_SETTLE_STEPS = 10  # control steps (0.5 s) the scene settles after an object perturbation
PUSH_MAX_STEPS = 60  # control steps of the closed-loop OSC push (gripper_xy)
PUSH_TOL = 0.001  # m
MAX_ATTEMPTS = 12  # directions tried before a requested failure is declared impossible here
OTHER_OBJECT_TOL = 0.01  # m: a perturbation that moves another object further is rejected
MIN_SETTLED_TILT_DEG = 20.0  # a laydown whose object rolls back below this is no laydown: rejected
# m: lifts tried, lowest first, to clear contacts (App. E: "a small lift when needed"). A plate
# standing on its rim needs ~its radius; a bowl shifted off the ramekin it sits on needs a few cm.
LIFT_STEPS = np.arange(0.0, 0.1201, 0.005)


def subtree_bodies(model: Any, root: int) -> np.ndarray:
    """Ids of the bodies in ``root``'s subtree (an object's links)."""
    ids = [root]
    for b in range(root + 1, model.nbody):
        if model.body_parentid[b] in ids:
            ids.append(b)
    return np.asarray(ids)


def max_penetration(model: Any, data: Any, bodies: np.ndarray) -> tuple[float, str]:
    """Deepest contact between ``bodies`` and any other body, and that body's name."""
    deepest, other = 0.0, ""
    inside = set(int(b) for b in bodies)
    for i in range(data.ncon):
        c = data.contact[i]
        b1, b2 = int(model.geom_bodyid[c.geom1]), int(model.geom_bodyid[c.geom2])
        if (b1 in inside) == (b2 in inside):
            continue
        if -c.dist > deepest:
            deepest = -float(c.dist)
            ob = b2 if b1 in inside else b1
            other = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, ob) or str(ob)
    return deepest, other


def project_to_camera(model: Any, data: Any, cam: str, point: np.ndarray) -> np.ndarray:
    """Normalised image coordinates (u, v in [0, 1] when visible) of a world point."""
    cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, cam)
    rel = data.cam_xmat[cid].reshape(3, 3).T @ (point - data.cam_xpos[cid])
    if rel[2] >= 0:  # MuJoCo cameras look along -z
        return np.array([np.inf, np.inf])
    f = 0.5 / np.tan(np.deg2rad(model.cam_fovy[cid]) / 2)
    return np.array([0.5 + f * rel[0] / -rel[2], 0.5 - f * rel[1] / -rel[2]])


def table_bounds(model: Any, data: Any) -> tuple[np.ndarray, np.ndarray] | None:
    """XY (lo, hi) of the scene's table top, from its collision box."""
    for g in range(model.ngeom):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or ""
        if name.endswith("table_collision") and model.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX:
            c, half = data.geom_xpos[g][:2], model.geom_size[g][:2]
            return c - half, c + half
    return None


def _border(uv: np.ndarray) -> float:
    """Distance of normalised image coordinates to the nearest image edge (negative outside)."""
    return float(min(uv.min(), 1.0 - uv.max()))


def workspace_violation(
    raw_env: Any, point: np.ndarray, camera: str = "agentview", reference: np.ndarray | None = None
) -> str | None:
    """Why ``point`` is not a valid place for the perturbed object / gripper, or None if it is.

    ``reference`` (the pre-perturbation position) relaxes the view border for objects that already
    sit closer to the image edge than ``VIEW_MARGIN``: they must then only stay that far inside.
    """
    env = raw_env.env
    model, data = env.sim.model._model, env.sim.data._data
    base = np.asarray(env.robots[0].base_pos)
    d = point[:2] - base[:2]
    if np.linalg.norm(d) > REACH_RADIUS:
        return f"out of reach ({np.linalg.norm(d):.3f} m from the robot base > {REACH_RADIUS})"
    if d[0] < MIN_BASE_DX:
        return "too close to the robot base"
    bounds = table_bounds(model, data)
    if bounds is not None:
        lo, hi = bounds
        if np.any(point[:2] < lo + TABLE_MARGIN) or np.any(point[:2] > hi - TABLE_MARGIN):
            return "off the table"
    margin = VIEW_MARGIN
    if reference is not None:
        margin = min(margin, max(_border(project_to_camera(model, data, camera, reference)), 0.0))
    if _border(project_to_camera(model, data, camera, point)) < margin:
        return f"outside the {camera} camera's view"
    return None


def tilt_deg(quat_before_wxyz: np.ndarray, quat_after_wxyz: np.ndarray) -> float:
    """How far the object's originally upward-pointing direction has tilted from vertical.

    Works whatever the mesh's local axes are, and ignores spin about the vertical.
    """
    r0, r1 = np.empty(9), np.empty(9)
    mujoco.mju_quat2Mat(r0, quat_before_wxyz)
    mujoco.mju_quat2Mat(r1, quat_after_wxyz)
    up_local = r0.reshape(3, 3).T @ np.array([0.0, 0.0, 1.0])
    cos = float(np.clip((r1.reshape(3, 3) @ up_local)[2], -1.0, 1.0))
    return float(np.degrees(np.arccos(cos)))


def tilted_quat(quat_wxyz: np.ndarray, axis: str, sign: int, angle_deg: float) -> np.ndarray:
    """``quat`` rotated by ``sign * angle`` about the world X or Y axis."""
    rot = np.empty(4)
    mujoco.mju_axisAngle2Quat(rot, np.eye(3)[{"x": 0, "y": 1}[axis]], sign * np.deg2rad(angle_deg))
    out = np.empty(4)
    mujoco.mju_mulQuat(out, rot, quat_wxyz)
    return out


def goal_objects(meta: dict[str, Any]) -> list[tuple[list[str], str]]:
    """(predicate, object) for each goal predicate whose first argument is a movable object."""
    return [(pred, pred[1]) for pred in meta["goal_state"] if len(pred) == 3 and pred[1] in meta["objects"]]


def _injection_step(env: B2FFLiberoEnv, pos_cmd: np.ndarray | None = None) -> None:
    """One control step the policy does not see: hold the pose (or move by ``pos_cmd``), keep the
    last gripper command."""
    a = np.zeros(7)
    if pos_cmd is not None:
        a[:3] = pos_cmd
    a[-1] = env._episode["gripper_cmd"]
    env._raw_obs, _, success, _ = env._raw.step(a)
    env._episode["success"] = env._episode["success"] or bool(success)


def _object_xy(env: B2FFLiberoEnv) -> dict[str, np.ndarray]:
    data = env._raw.env.sim.data
    return {n: data.qpos[a[0] : a[0] + 3].copy() for n, a in env._obj_qpos_addr.items()}


def _resolve_object(env: B2FFLiberoEnv, spec: FailureSpec) -> str:
    if spec.object is not None:
        return spec.object
    # Paper App. E: the target or goal object; for a multi-step goal, one not yet in its goal state.
    goals = goal_objects(env._meta)
    for pred, name in goals:
        if not env._raw.env._eval_predicate(pred):
            return name
    return goals[0][1]


def inject_failure(env: B2FFLiberoEnv, spec: FailureSpec) -> None:
    """Apply ``spec`` at the end of policy sim step ``spec.step``, retrying other directions."""
    ep = env._episode
    rng = env.np_random
    before = env.snapshot()
    attempts: list[dict[str, Any]] = []
    obj = None if spec.type == "gripper_xy" else _resolve_object(env, spec)
    params = spec.to_dict()
    result = None
    # Same type, bin and magnitude; other directions drawn from the env's RNG.
    if spec.type == "object_laydown":
        others = [(ax, sg) for ax in ("x", "y") for sg in (1, -1) if (ax, sg) != (spec.axis, spec.sign)]
        retries = [{"axis": ax, "sign": sg} for ax, sg in (others[i] for i in rng.permutation(len(others)))]
    else:
        retries = [{"direction_deg": float(d)} for d in rng.uniform(0.0, 360.0, MAX_ATTEMPTS - 1)]
    for k in range(1 + len(retries)):
        if k > 0:
            params = {**params, **retries[k - 1]}
        result, reason = _apply(env, spec.type, spec.bin, params, obj)
        if result is not None:
            break
        attempts.append(
            {k2: params[k2] for k2 in ("direction_deg", "axis", "sign") if k2 in params} | {"rejected": reason}
        )
        _restore_keep_rng(env, before)
    info = ep["failure_info"]
    info.update({"object": obj, "attempts": attempts, "sim_step": ep["t"]})
    if result is None:
        info["injected"] = False
        info["error"] = f"no valid {spec.type} perturbation in bin {spec.bin} after {MAX_ATTEMPTS} directions"
        return
    info.update({"injected": True, "applied": result, "used": {k2: params[k2] for k2 in params if k2 != "step"}})
    # Paper App. B.1: a perturbation between two decision chunks starts recovery at the next one.
    ep["recovery_entry"] = math.ceil(ep["t"] / env.decision_chunk)


def _restore_keep_rng(env: B2FFLiberoEnv, snap: snapshot.SimSnapshot) -> None:
    """Undo a rejected attempt: sim, observation and success flag; the RNG stream goes on."""
    snapshot.restore(env._raw, snap)
    env._raw_obs = copy.deepcopy(snap.extra["raw_obs"])
    env._episode["success"] = snap.extra["episode"]["success"]


def _apply(
    env: B2FFLiberoEnv, ftype: str, fbin: int, p: dict[str, Any], obj: str | None
) -> tuple[dict[str, Any] | None, str]:
    e = env._raw.env
    model, data = e.sim.model._model, e.sim.data._data
    objs_before = _object_xy(env)
    if ftype == "gripper_xy":
        eef0 = data.site_xpos[e.robots[0].eef_site_id].copy()
        th = np.deg2rad(p["direction_deg"])
        target = eef0 + p["magnitude_m"] * np.array([np.cos(th), np.sin(th), 0.0])
        why = workspace_violation(env._raw, target)
        if why:
            return None, why
        # Closed-loop OSC push: the policy is not queried while it is applied (see README).
        for _ in range(PUSH_MAX_STEPS):
            err = target - data.site_xpos[e.robots[0].eef_site_id]
            if np.linalg.norm(err[:2]) < PUSH_TOL:
                break
            _injection_step(env, np.clip(1.5 * err / 0.05, -1.0, 1.0))
        for _ in range(3):
            _injection_step(env)
        eef1 = data.site_xpos[e.robots[0].eef_site_id].copy()
        disp = eef1[:2] - eef0[:2]
        applied = {
            "magnitude_m": float(np.linalg.norm(disp)),
            "direction_deg": float(np.degrees(np.arctan2(disp[1], disp[0])) % 360),
            "dz_m": float(eef1[2] - eef0[2]),
        }
        if not in_bin(ftype, fbin, applied["magnitude_m"]):
            return None, f"push reached {applied['magnitude_m']:.4f} m, outside bin {FAILURE_BINS[ftype][fbin]}"
        objs_after = _object_xy(env)
        for n in objs_before:
            moved = np.linalg.norm(objs_after[n][:2] - objs_before[n][:2])
            carried = np.linalg.norm((objs_after[n][:2] - objs_before[n][:2]) - disp) < 0.015
            if moved > OTHER_OBJECT_TOL and not carried:
                return None, f"push moved {n} by {moved:.3f} m"
        return applied, ""

    qa, va = env._obj_qpos_addr[obj], env._obj_qvel_addr[obj]
    pose0 = data.qpos[qa[0] : qa[1]].copy()  # pos (3) + quat wxyz (4)
    new = pose0.copy()
    if ftype == "object_xy":
        th = np.deg2rad(p["direction_deg"])
        new[:2] += p["magnitude_m"] * np.array([np.cos(th), np.sin(th)])
    else:
        new[3:] = tilted_quat(pose0[3:], p["axis"], p["sign"], p["angle_deg"])
    why = workspace_violation(env._raw, new[:3], reference=pose0[:3])
    if why:
        return None, why
    lift_used = None
    for lift in LIFT_STEPS:
        data.qpos[qa[0] : qa[1]] = new + np.array([0, 0, lift, 0, 0, 0, 0])
        data.qvel[va[0] : va[1]] = 0.0
        mujoco.mj_forward(model, data)
        depth, other = max_penetration(model, data, env._obj_bodies[obj])
        if depth <= PENETRATION_TOL:
            lift_used = lift
            break
    if lift_used is None:
        return None, f"interpenetrates {other} by {depth * 1000:.1f} mm"
    placed = data.qpos[qa[0] : qa[1]].copy()
    for _ in range(INJECT_SETTLE_STEPS):
        _injection_step(env)
    pose1 = data.qpos[qa[0] : qa[1]].copy()
    disp = pose1[:2] - pose0[:2]
    applied = {
        "magnitude_m": float(np.linalg.norm(disp)),  # after settling
        "direction_deg": float(np.degrees(np.arctan2(disp[1], disp[0])) % 360),
        # Laydown: the tilt written into the free joint, measured from the sim pose, and where
        # the dynamics left it (round-based objects such as bowls roll partly back).
        "tilt_deg": tilt_deg(pose0[3:], placed[3:]),
        "settled_tilt_deg": tilt_deg(pose0[3:], pose1[3:]),
        "lift_m": float(lift_used),
        "dz_m": float(pose1[2] - pose0[2]),
    }
    value = applied["magnitude_m"] if ftype == "object_xy" else applied["tilt_deg"]
    if not in_bin(ftype, fbin, value):
        return None, f"applied {value:.4g}, outside bin {FAILURE_BINS[ftype][fbin]}"
    if ftype == "object_laydown" and applied["settled_tilt_deg"] < MIN_SETTLED_TILT_DEG:
        return None, f"object rolled back upright (settled tilt {applied['settled_tilt_deg']:.1f} deg)"
    why = workspace_violation(env._raw, pose1[:3], reference=pose0[:3])
    if why:
        return None, f"after settling: {why}"
    objs_after = _object_xy(env)
    for n in objs_before:
        if n != obj and np.linalg.norm(objs_after[n][:2] - objs_before[n][:2]) > OTHER_OBJECT_TOL:
            return None, f"moved {n} too"
    return applied, ""
