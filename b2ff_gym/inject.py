"""Geometry and validity checks for failure injection (paper App. E): contacts, workspace, view.

The guard rejects a perturbation that interpenetrates another body, leaves the table workspace or the
agentview camera's view, or goes out of the arm's reach. All functions read a raw robosuite env.
"""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np

PENETRATION_TOL = 0.003  # m; resting contacts in LIBERO scenes sit at ~-1 mm
REACH_RADIUS = 0.85  # m from the robot base in XY (Panda reach ~0.855 m)
MIN_BASE_DX = 0.25  # m in front of the robot base (nothing reachable top-down beneath the arm)
VIEW_MARGIN = 0.06  # fraction of the image kept as a border
TABLE_MARGIN = 0.03  # m from the table edge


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
