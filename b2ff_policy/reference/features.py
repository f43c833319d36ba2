"""Observation features of the reference policy (numpy only; paper App. C.1's role of z(x)).

One fixed layout per suite (object slots and articulation joints padded to the suite maximum, as
``b2ff_gym`` pads ``object_state`` when no task is fixed):

    robot   eef pos (3), eef rotation as its first two matrix columns (6), gripper opening (2)
    slot k  object pos (3), object pos - eef pos (3), rotation columns (6)        k < n_slots
    joints  articulation qpos (n_joints)

Absolute and eef-relative object positions are both present (which one drives recovery is measured,
not assumed: issue 4). Padded slots are zero. A milestone payload lives in the same space, so
``encode`` treats observations and milestones alike.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from numpy.typing import NDArray

ROBOT_DIM = 11
SLOT_DIM = 12
# what the action head sees of (x, v - x) (issue 4: the representation is measured, not assumed)
ACTION_FEATURES = ("both", "absolute", "relative")


def quat_xyzw_to_rot6(q: NDArray[np.floating]) -> NDArray[np.float32]:
    """(..., 4) xyzw quaternions -> (..., 6) first two rotation-matrix columns (continuous, sign-free)."""
    q = np.asarray(q, np.float64)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q / np.where(n > 0, n, 1.0), -1, 0)
    c0 = np.stack([1 - 2 * (y * y + z * z), 2 * (x * y + z * w), 2 * (x * z - y * w)], -1)
    c1 = np.stack([2 * (x * y - z * w), 1 - 2 * (x * x + z * z), 2 * (y * z + x * w)], -1)
    return np.concatenate([c0, c1], -1).astype(np.float32)


def rot6_to_quat_xyzw(r6: NDArray[np.floating]) -> NDArray[np.float64]:
    """(6,) two rotation columns (possibly predicted, not orthonormal) -> (4,) unit xyzw quaternion
    (Gram-Schmidt, then the third column as their cross product)."""
    import mujoco

    c0, c1 = np.asarray(r6[:3], np.float64), np.asarray(r6[3:6], np.float64)
    c0 = c0 / max(np.linalg.norm(c0), 1e-9)
    c1 = c1 - c0 * (c0 @ c1)
    c1 = c1 / max(np.linalg.norm(c1), 1e-9)
    mat = np.stack([c0, c1, np.cross(c0, c1)], 1)
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, mat.reshape(-1))
    return np.array([q[1], q[2], q[3], q[0]])


@dataclasses.dataclass(frozen=True)
class FeatureSpec:
    """Feature layout of one suite."""

    n_slots: int  # object slots (suite maximum)
    n_joints: int  # articulation joints (suite maximum)

    @property
    def dim(self) -> int:
        return ROBOT_DIM + SLOT_DIM * self.n_slots + self.n_joints

    def __call__(
        self, state: NDArray[np.floating], object_state: NDArray[np.floating], n_objects: int, n_joints: int
    ) -> NDArray[np.float32]:
        """Features of (T, 16) ``state`` and (T, 7 * n_objects + n_joints) ``object_state`` -> (T, dim).

        ``n_objects`` / ``n_joints``: the task's own counts (the layout of its unpadded object_state).
        """
        state = np.atleast_2d(np.asarray(state, np.float32))
        obj = np.atleast_2d(np.asarray(object_state, np.float32))
        t = state.shape[0]
        if n_objects > self.n_slots or n_joints > self.n_joints:
            raise ValueError(
                f"task has {n_objects} objects / {n_joints} joints; the suite layout has "
                f"{self.n_slots} / {self.n_joints}"
            )
        out = np.zeros((t, self.dim), np.float32)
        eef = state[:, 0:3]
        out[:, 0:3] = eef
        out[:, 3:9] = quat_xyzw_to_rot6(state[:, 3:7])
        out[:, 9:11] = state[:, 7:9]
        for k in range(n_objects):
            pos, quat = obj[:, 7 * k : 7 * k + 3], obj[:, 7 * k + 3 : 7 * k + 7]
            b = ROBOT_DIM + SLOT_DIM * k
            out[:, b : b + 3] = pos
            out[:, b + 3 : b + 6] = pos - eef
            out[:, b + 6 : b + 12] = quat_xyzw_to_rot6(quat)
        j0 = ROBOT_DIM + SLOT_DIM * self.n_slots
        out[:, j0 : j0 + n_joints] = obj[:, 7 * n_objects : 7 * n_objects + n_joints]
        return out

    def to_pose(
        self, f: NDArray[np.floating], n_objects: int, n_joints: int, arm_joints: NDArray[np.floating]
    ) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        """(F,) features -> (16,) ``state`` and (7 * n_objects + n_joints,) ``object_state`` (the env's
        layouts, for ``B2FFLiberoEnv.render_state``). Features hold no arm joints: ``arm_joints`` (7,)
        fills them (an IK seed)."""
        f = np.asarray(f, np.float64)
        state = np.concatenate([f[0:3], rot6_to_quat_xyzw(f[3:9]), f[9:11], np.asarray(arm_joints, np.float64)])
        obj = []
        for k in range(n_objects):
            b = ROBOT_DIM + SLOT_DIM * k
            obj += [f[b : b + 3], rot6_to_quat_xyzw(f[b + 6 : b + 12])]
        j0 = ROBOT_DIM + SLOT_DIM * self.n_slots
        obj.append(f[j0 : j0 + n_joints])
        return state.astype(np.float32), np.concatenate(obj).astype(np.float32)


def world_xy_masks(spec: FeatureSpec, n_objects: int) -> NDArray[np.float32]:
    """(2, dim) 0/1 masks of the world-frame x and y features of a task with ``n_objects`` objects:
    the eef position and each used slot's object position (relative offsets, rotations and padded slots
    stay out). A common table-plane translation of the scene adds ``d[0] * m[0] + d[1] * m[1]``."""
    m = np.zeros((2, spec.dim), np.float32)
    for axis in (0, 1):
        m[axis, axis] = 1
        for k in range(n_objects):
            m[axis, ROBOT_DIM + SLOT_DIM * k + axis] = 1
    return m


def action_feature_mask(dim: int, n_slots: int, mode: str) -> NDArray[np.float32]:
    """(dim,) 0/1 mask of the features the action head reads, for one ``ACTION_FEATURES`` mode.

    both       everything
    absolute   drops the eef-relative object positions (world-frame poses only)
    relative   drops the world-frame eef and object positions (object-centric: object - eef offsets,
               rotations, gripper and articulation joints stay)
    """
    if mode not in ACTION_FEATURES:
        raise ValueError(f"action_features {mode!r} is not one of {', '.join(ACTION_FEATURES)}")
    m = np.ones(dim, np.float32)
    if mode == "relative":
        m[0:3] = 0
    for k in range(n_slots):
        b = ROBOT_DIM + SLOT_DIM * k
        if mode == "absolute":
            m[b + 3 : b + 6] = 0
        elif mode == "relative":
            m[b : b + 3] = 0
    return m
