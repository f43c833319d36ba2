"""Rendering for ``B2FFLiberoEnv``: upright camera frames, and any ``state`` / ``object_state`` posed and
rendered without simulating (damped-least-squares IK for the arm)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import mujoco
import numpy as np

from b2ff_gym import snapshot
from b2ff_gym.suites import POSE_DIM, unpad_object_state

if TYPE_CHECKING:
    from b2ff_gym.env import B2FFLiberoEnv


def render_camera(env: B2FFLiberoEnv, cam: str) -> np.ndarray:
    h, w = env.camera_size
    # MuJoCo's offscreen buffer is bottom-up: flip to an upright image.
    return np.ascontiguousarray(env._raw.env.sim.render(w, h, camera_name=cam)[::-1])


def render_state(
    env: B2FFLiberoEnv, state: Any, object_state: Any, *, solve_ik: bool = True, ik_iters: int = 200
) -> dict[str, np.ndarray]:
    """Images of the current task with the robot and objects posed as in ``state`` / ``object_state``
    (the layouts of ``obs["state"]`` / ``obs["object_state"]``, exact or suite-padded), e.g. a
    predicted milestone (the bank filmstrip). Nothing is simulated: poses are written into
    the sim, the cameras render, and the sim is put back exactly.

    ``state[9:16]`` (arm joints) seeds the arm; with ``solve_ik`` damped least squares then moves it
    to the eef pose ``state[0:7]`` (a predicted state's joints need not match its eef pose).
    Needs a renderer: make the env with ``obs_mode="rgb"``/``"rgb+state"`` or ``render_mode="rgb_array"``.
    """
    if not env._needs_renderer:
        raise RuntimeError(
            "render_state needs a renderer: make the env with obs_mode='rgb+state' (or render_mode='rgb_array')"
        )
    if env._raw is None or not env._episode:
        raise RuntimeError("call reset() before render_state()")
    state = np.asarray(state, np.float64).reshape(-1)
    obj = np.asarray(object_state, np.float64).reshape(-1)
    n_obj, n_j = len(env._meta["objects"]), len(env._meta["articulation_joints"])
    if state.shape != (16,):
        raise ValueError(
            f"state must have 16 values (eef pos, eef quat xyzw, gripper 2, arm joints 7), not {state.shape}"
        )
    obj = unpad_object_state(obj, n_obj, n_j, env.n_object_slots, env.n_joint_slots)
    e = env._raw.env
    model, data = e.sim.model._model, e.sim.data._data
    robot = e.robots[0]
    snap = snapshot.capture(env._raw)
    try:
        for i, n in enumerate(env._meta["objects"]):
            a = env._obj_qpos_addr[n][0]
            pos, q = obj[i * POSE_DIM : i * POSE_DIM + 3], obj[i * POSE_DIM + 3 : (i + 1) * POSE_DIM]
            data.qpos[a : a + 3] = pos
            data.qpos[a + 3 : a + 7] = np.array([q[3], q[0], q[1], q[2]]) / max(np.linalg.norm(q), 1e-9)
        for j, addr in enumerate(env._joint_qpos_addr):
            data.qpos[addr] = obj[n_obj * POSE_DIM + j]
        data.qpos[robot._ref_gripper_joint_pos_indexes] = state[7:9]
        arm = np.asarray(robot._ref_joint_pos_indexes)
        data.qpos[arm] = state[9:16]
        data.qvel[:] = 0
        mujoco.mj_forward(model, data)
        if solve_ik:
            _ik(env, state[0:3], state[3:7], ik_iters)
        return {key: render_camera(env, cam) for key, cam in env.cameras.items()}
    finally:
        snapshot.restore(env._raw, snap)


def _ik(env: B2FFLiberoEnv, pos: np.ndarray, quat_xyzw: np.ndarray, iters: int) -> None:
    """Damped-least-squares IK of the arm to an eef pose (grip-site position, hand-body rotation,
    as robosuite's ``eef_pos`` / ``eef_quat`` observables define them); leaves the sim posed."""
    e = env._raw.env
    model, data = e.sim.model._model, e.sim.data._data
    robot = e.robots[0]
    arm_q = np.asarray(robot._ref_joint_pos_indexes)
    arm_v = np.asarray(robot._ref_joint_vel_indexes)
    site = robot.eef_site_id
    body = model.body(robot.robot_model.eef_name).id
    target = np.zeros(9)
    q = np.asarray(quat_xyzw, np.float64)
    mujoco.mju_quat2Mat(target, np.array([q[3], q[0], q[1], q[2]]) / max(np.linalg.norm(q), 1e-9))
    r_tgt = target.reshape(3, 3)
    jp, jr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    lo, hi = model.jnt_range[[model.joint(j).id for j in robot.robot_joints]].T
    for _ in range(iters):
        r_cur = data.xmat[body].reshape(3, 3)
        err = np.concatenate([pos - data.site_xpos[site], 0.5 * np.cross(r_cur.T, r_tgt.T).sum(0)])
        if np.linalg.norm(err[:3]) < 1e-4 and np.linalg.norm(err[3:]) < 1e-3:
            break
        mujoco.mj_jacSite(model, data, jp, None, site)
        mujoco.mj_jacBody(model, data, None, jr, body)
        jac = np.vstack([jp[:, arm_v], jr[:, arm_v]])
        dq = jac.T @ np.linalg.solve(jac @ jac.T + 1e-4 * np.eye(6), err)
        data.qpos[arm_q] = np.clip(data.qpos[arm_q] + dq, lo, hi)
        mujoco.mj_forward(model, data)
