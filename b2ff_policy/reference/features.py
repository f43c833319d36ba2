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


def quat_xyzw_to_rot6(q: NDArray[np.floating]) -> NDArray[np.float32]:
    """(..., 4) xyzw quaternions -> (..., 6) first two rotation-matrix columns (continuous, sign-free)."""
    q = np.asarray(q, np.float64)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q / np.where(n > 0, n, 1.0), -1, 0)
    c0 = np.stack([1 - 2 * (y * y + z * z), 2 * (x * y + z * w), 2 * (x * z - y * w)], -1)
    c1 = np.stack([2 * (x * y - z * w), 1 - 2 * (x * x + z * z), 2 * (y * z + x * w)], -1)
    return np.concatenate([c0, c1], -1).astype(np.float32)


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
