"""robosuite's operational-space control law (``OperationalSpaceController.run_controller`` with fixed
impedance, no interpolators: LIBERO's configuration) as one compiled call, for ``physics="split"``.

It computes the same law as robosuite, on the same inputs, in the same order of operations: the arm's
7x7 block of the mass matrix inverted densely, the three task-space inertias by pseudo-inverse, the
nullspace posture torques, then the torque limits. It is *not* MuJoCo's ``mj_solveM``: that solves with
the whole mass matrix, and the arm's block of M^-1 is not the inverse of M's arm block (the fingers hang
off the arm), so it would be another control law. What changes is only where the arithmetic runs (one
numba call instead of ~40 numpy calls and attribute reads per substep), so results agree with
robosuite's to rounding: ``tests/b2ff_gym/test_split_step.py`` holds it to a relative 1e-9.
"""

from __future__ import annotations

import numba
import numpy as np

_JOINT_KP = 10.0  # robosuite nullspace_torques' default joint_kp


@numba.njit(cache=True)
def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.empty(3)
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]
    return out


@numba.njit(cache=True)
def _spd_inverse(a: np.ndarray) -> tuple[np.ndarray, bool]:
    """(A^-1, True) through A = L L^T for a symmetric positive definite A; (_, False) when a pivot is
    below 1e-12 of A's largest diagonal entry (nearly singular: the caller uses inv / pinv instead)."""
    n = a.shape[0]
    low = np.zeros((n, n))
    scale = 0.0
    for i in range(n):
        scale = max(scale, a[i, i])
    for j in range(n):
        s = a[j, j]
        for k in range(j):
            s -= low[j, k] * low[j, k]
        if not s > 1e-12 * scale:
            return low, False
        d = np.sqrt(s)
        low[j, j] = d
        for i in range(j + 1, n):
            t = a[i, j]
            for k in range(j):
                t -= low[i, k] * low[j, k]
            low[i, j] = t / d
    # L^-1 by forward substitution, then A^-1 = L^-T L^-1
    li = np.zeros((n, n))
    for c in range(n):
        for i in range(c, n):
            t = 1.0 if i == c else 0.0
            for k in range(c, i):
                t -= low[i, k] * li[k, c]
            li[i, c] = t / low[i, i]
    out = np.empty((n, n))
    for i in range(n):
        for j in range(i, n):
            t = 0.0
            for k in range(j, n):
                t += li[k, i] * li[k, j]
            out[i, j] = t
            out[j, i] = t
    return out, True


@numba.njit(cache=True)
def _inv(a: np.ndarray) -> np.ndarray:
    out, ok = _spd_inverse(a)
    return out if ok else np.ascontiguousarray(np.linalg.inv(a))


@numba.njit(cache=True)
def _pinv(a: np.ndarray) -> np.ndarray:
    out, ok = _spd_inverse(a)
    return out if ok else np.ascontiguousarray(np.linalg.pinv(a))


@numba.njit(cache=True)
def osc_torques(
    full_m: np.ndarray,  # (nv, nv) float64: the dense mass matrix (mj_fullM)
    jacp: np.ndarray,  # (3, nv) float64: the eef site's translational Jacobian (mj_jacSite)
    jacr: np.ndarray,  # (3, nv) float64: its rotational Jacobian
    qpos: np.ndarray,  # (nq,) float64
    qvel: np.ndarray,  # (nv,) float64
    qfrc_bias: np.ndarray,  # (nv,) float64: Coriolis, centrifugal and gravity forces (torque compensation)
    qpos_index: np.ndarray,  # (n,) int64: the arm joints' qpos addresses
    qvel_index: np.ndarray,  # (n,) int64: their dof addresses
    ee_pos: np.ndarray,  # (3,) float64: eef site position
    ee_ori: np.ndarray,  # (3, 3) float64: eef site orientation
    goal_pos: np.ndarray,  # (3,)
    goal_ori: np.ndarray,  # (3, 3)
    kp: np.ndarray,  # (6,)
    kd: np.ndarray,  # (6,)
    initial_joint: np.ndarray,  # (n,): the nullspace posture target
    uncoupling: bool,  # robosuite's uncouple_pos_ori
) -> np.ndarray:
    """(n,) float64 joint torques: what robosuite's ``run_controller()`` returns (before the torque limits)."""
    n = qvel_index.shape[0]
    ee_pos_vel = jacp @ qvel
    ee_ori_vel = jacr @ qvel
    j_pos = np.empty((3, n))
    j_ori = np.empty((3, n))
    mass = np.empty((n, n))
    joint_pos = np.empty(n)
    joint_vel = np.empty(n)
    bias = np.empty(n)
    for a in range(n):
        ia = qvel_index[a]
        for r in range(3):
            j_pos[r, a] = jacp[r, ia]
            j_ori[r, a] = jacr[r, ia]
        for b in range(n):
            mass[a, b] = full_m[ia, qvel_index[b]]
        joint_pos[a] = qpos[qpos_index[a]]
        joint_vel[a] = qvel[ia]
        bias[a] = qfrc_bias[ia]
    j_full = np.empty((6, n))
    j_full[:3] = j_pos
    j_full[3:] = j_ori
    # orientation_error(goal_ori, ee_ori)
    ori_error = 0.5 * (
        _cross(ee_ori[:, 0].copy(), goal_ori[:, 0].copy())
        + _cross(ee_ori[:, 1].copy(), goal_ori[:, 1].copy())
        + _cross(ee_ori[:, 2].copy(), goal_ori[:, 2].copy())
    )
    desired_force = (goal_pos - ee_pos) * kp[0:3] + (-ee_pos_vel) * kd[0:3]
    desired_torque = ori_error * kp[3:6] + (-ee_ori_vel) * kd[3:6]
    # opspace_matrices
    m_inv = _inv(mass)
    lambda_full = _pinv((j_full @ m_inv) @ j_full.T)
    jbar = (m_inv @ j_full.T) @ lambda_full
    nullspace = np.eye(n) - jbar @ j_full
    wrench = np.empty(6)
    if uncoupling:
        lambda_pos = _pinv((j_pos @ m_inv) @ j_pos.T)
        lambda_ori = _pinv((j_ori @ m_inv) @ j_ori.T)
        wrench[:3] = lambda_pos @ desired_force
        wrench[3:] = lambda_ori @ desired_torque
    else:
        ft = np.empty(6)
        ft[:3] = desired_force
        ft[3:] = desired_torque
        wrench[:] = lambda_full @ ft
    torques = j_full.T @ wrench + bias
    # nullspace_torques (critically damped posture)
    joint_kv = np.sqrt(_JOINT_KP) * 2
    pose_torques = mass @ (_JOINT_KP * (initial_joint - joint_pos) - joint_kv * joint_vel)
    return torques + nullspace.T @ pose_torques


@numba.njit(cache=True)
def osc_hold(
    full_m: np.ndarray,
    jacp: np.ndarray,
    jacr: np.ndarray,
    qpos: np.ndarray,
    qvel: np.ndarray,
    qfrc_bias: np.ndarray,
    qpos_index: np.ndarray,
    qvel_index: np.ndarray,
    ee_pos: np.ndarray,
    ee_ori: np.ndarray,
    goal_pos: np.ndarray,
    goal_ori: np.ndarray,
    kp: np.ndarray,
    kd: np.ndarray,
    initial_joint: np.ndarray,
    uncoupling: bool,
    low: np.ndarray,  # (n,) torque limits
    high: np.ndarray,
    ctrl: np.ndarray,  # (nu,) float64: MuJoCo's data.ctrl, written in place
    arm_idx: np.ndarray,  # (n,) int64: the arm's actuators
    grip_idx: np.ndarray,  # (g,) int64: the gripper's actuators
    grip_bias: np.ndarray,  # (g,) their ctrlrange midpoints
    grip_weight: np.ndarray,  # (g,) their ctrlrange half-widths
    grip_current: np.ndarray,  # (g,) the Panda gripper's current_action, advanced in place
    grip_step: np.ndarray,  # (g,) [-1, 1] * speed * sign(gripper action)
) -> np.ndarray:
    """One substep between policy steps of ``SingleArm.control`` with a Panda gripper: the clipped OSC
    torques (:func:`osc_torques`) and the gripper's ramped command, written into ``ctrl``; returns the
    clipped torques (robosuite's ``robot.torques``)."""
    tau = osc_torques(
        full_m, jacp, jacr, qpos, qvel, qfrc_bias, qpos_index, qvel_index, ee_pos, ee_ori, goal_pos, goal_ori, kp, kd,
        initial_joint, uncoupling,
    )  # fmt: skip
    tau = np.minimum(np.maximum(tau, low), high)
    for g in range(grip_idx.shape[0]):
        grip_current[g] = min(max(grip_current[g] + grip_step[g], -1.0), 1.0)
        ctrl[grip_idx[g]] = grip_bias[g] + grip_weight[g] * grip_current[g]
    for a in range(arm_idx.shape[0]):
        ctrl[arm_idx[a]] = tau[a]
    return tau
