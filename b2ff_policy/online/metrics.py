"""The online-trigger metric pool (paper App. B.2, Table "online-trigger metric pool").

Every metric reads proprioceptive history only: ``obs["state"]`` at the decision points (eef position,
eef quaternion, gripper finger qpos, joint positions: ``b2ff_gym.env.STATE_DIM``) and the executed
action chunks. No images, no ``object_state``, no bank, selector or candidate rollouts, and never
``info["failure"]`` or ``info["recovery_entry"]``. A metric is fitted on successful trajectories of
the policy (``fit`` -> arrays, stored as safetensors) and scores a trajectory causally: ``scores`` gives
one value after each executed chunk, a function of the history up to that chunk only (``start``: from
chunk ``start`` on, so the online trigger scores only its newest chunk). Larger means
more anomalous; the trigger fires when a score crosses its calibrated threshold (``calibration.py``).

The paper names the metrics and their evidence; how each is computed here is our choice, stated in
each class (TaskTop4 is not defined in the paper at all).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from b2ff_policy.registry import unknown_name_error

# obs["state"] layout (b2ff_gym.env): eef pos (3), eef quat xyzw (4), gripper qpos (2), joint pos (7)
EEF, GRIP, JOINTS = slice(0, 3), slice(7, 9), slice(9, 16)
STATE_DIM = 16
Params = dict[str, NDArray[Any]]


@dataclasses.dataclass
class Trajectory:
    """One episode's proprioceptive history: ``states[k]`` is ``obs["state"]`` after k executed chunks
    (``states[0]``: the first observation), ``chunks[k]`` the chunk executed from ``states[k]``."""

    task: int
    states: NDArray[np.float32]  # (T + 1, 16)
    chunks: NDArray[np.float32]  # (T, L, 7)

    def __post_init__(self) -> None:
        self.states = np.asarray(self.states, np.float64).reshape(-1, STATE_DIM)
        self.chunks = np.asarray(self.chunks, np.float64).reshape(len(self.chunks), -1, 7)
        if len(self.states) != len(self.chunks) + 1:
            raise ValueError(
                f"a trajectory needs one state more than chunks (the state each chunk led to): "
                f"got {len(self.states)} states and {len(self.chunks)} chunks"
            )

    @property
    def n_chunks(self) -> int:
        return len(self.chunks)


class Metric(Protocol):
    """A registered trigger metric: ``fit`` on successful trajectories, ``scores`` per executed chunk."""

    name: str
    version: int  # bumped when what it computes changes: a calibration made with another version is refused

    def fit(self, trajs: list[Trajectory]) -> Params: ...

    def scores(self, params: Params, traj: Trajectory, start: int = 0) -> NDArray[np.float64]: ...  # (T - start,)


def _width(states: NDArray[np.float64]) -> NDArray[np.float64]:
    """Gripper opening: the two finger joints move in opposite directions."""
    return states[:, GRIP][:, 0] - states[:, GRIP][:, 1]


def _scale(x: NDArray[np.float64]) -> NDArray[np.float64]:
    sd = x.std(axis=0)
    return np.where(sd > 1e-8, sd, 1.0)


def _per_task_bank(trajs: list[Trajectory], feats: Any) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    rows = [feats(tr) for tr in trajs]
    task = np.concatenate([np.full(len(r), tr.task, np.int64) for r, tr in zip(rows, trajs, strict=True)])
    return np.concatenate(rows), task


def _task_rows(params: Params, task: int, key: str) -> NDArray[np.float64]:
    rows = params[key][params[f"{key}_task"] == task]
    if len(rows) == 0:
        known = sorted({int(x) for x in params[f"{key}_task"]})
        raise ValueError(f"the trigger was calibrated on tasks {known}, not task {task}")
    return rows


class TJ:
    """Trajectory deviation: the error of a small proprio predictor of the next chunk's outcome.

    A ridge regression from (the state before the chunk, the chunk's mean commanded translation and
    rotation, its last gripper command) to the chunk's eef displacement and gripper change, fitted on
    successful trajectories (one per suite: the controller's dynamics are the same in every task). The
    score is the RMS of the residual in units of the fitted residual spread: a gripper pushed away
    mid-chunk moved where no commanded action takes it."""

    name = "tj"
    version = 1
    ridge = 1e-3

    def _xy(self, tr: Trajectory, mu: Any, sd: Any) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        s0 = (tr.states[: tr.n_chunks] - mu) / sd
        a = tr.chunks
        x = np.concatenate([s0, a[:, :, :3].mean(1), a[:, :, 3:6].mean(1), a[:, -1:, 6], np.ones((len(a), 1))], 1)
        ds = np.diff(tr.states, axis=0)
        y = np.concatenate([ds[:, EEF], ds[:, GRIP]], 1)[: tr.n_chunks]
        return x, y

    def fit(self, trajs: list[Trajectory]) -> Params:
        allst = np.concatenate([tr.states for tr in trajs])
        mu, sd = allst.mean(0), _scale(allst)
        xs, ys = zip(*(self._xy(tr, mu, sd) for tr in trajs), strict=True)
        x, y = np.concatenate(xs), np.concatenate(ys)
        w = np.linalg.solve(x.T @ x + self.ridge * len(x) * np.eye(x.shape[1]), x.T @ y)
        return {"mu": mu, "sd": sd, "w": w, "res_sd": _scale(y - x @ w)}

    def scores(self, params: Params, traj: Trajectory, start: int = 0) -> NDArray[np.float64]:
        if traj.n_chunks <= start:
            return np.zeros(0)
        x, y = self._xy(traj, params["mu"], params["sd"])
        r = (y[start:] - x[start:] @ params["w"]) / params["res_sd"]
        return np.sqrt((r**2).mean(1))


class GP:
    """Gripper state: the gripper's opening outside the range that successful trajectories of this task
    had at this progress (within ``window`` chunks) under the same open/close command.

    A grasp that closed on nothing (the object moved, or the hand was pushed aside) closes further than
    any successful grasp; a gripper that stays open where successful runs held an object, wider. The
    score is the excess beyond the range in units of the suite's opening spread (0 inside it).

    The command of a chunk is the one it held throughout: a chunk whose gripper command changed on the
    way (a close sent only at its last action, say) ends with the fingers still between the two ranges,
    which is no evidence of either; it scores 0 and is not in the fitted bank. (Measured on the standard
    init states of Object task 3: a close sent at the chunk's last action, width still open, fired GP at
    2.3 spreads in 5 of 10 nominal episodes; the fingers take several control steps to follow.)"""

    name = "gp"
    version = 2  # 2: transition chunks are not scored (1: the last action's command counted)
    window = 3  # chunks either side of the current one whose successful openings count
    min_neighbours = 5  # fewer: the task's whole range under that command

    def _rows(self, tr: Trajectory) -> NDArray[np.float64]:
        """(k, opening after chunk k, held command: +-1, or 0 where the command changed within the chunk)."""
        k = np.arange(1, tr.n_chunks + 1, dtype=np.float64)
        if not tr.n_chunks:
            return np.zeros((0, 3))
        signs = np.sign(tr.chunks[:, :, 6])
        held = np.where((signs == signs[:, -1:]).all(1), signs[:, -1], 0.0)
        return np.stack([k, _width(tr.states[1:]), held], 1)

    def fit(self, trajs: list[Trajectory]) -> Params:
        bank, task = _per_task_bank(trajs, self._rows)
        keep = bank[:, 2] != 0  # transition chunks: the opening says nothing about either command
        bank, task = bank[keep], task[keep]
        return {"bank": bank, "bank_task": task, "scale": _scale(bank[:, 1:2])}

    def scores(self, params: Params, traj: Trajectory, start: int = 0) -> NDArray[np.float64]:
        bank = _task_rows(params, traj.task, "bank")
        out = np.zeros(max(0, traj.n_chunks - start))
        for i, (k, w, c) in enumerate(self._rows(traj)[start:]):
            if c == 0:
                continue  # the command changed within the chunk: the fingers are still following it
            same = bank[bank[:, 2] == c]
            near = same[np.abs(same[:, 0] - k) <= self.window]
            ref = near if len(near) >= self.min_neighbours else same
            if len(ref) == 0:
                continue  # a command this task's successful runs never gave: not this metric's evidence
            out[i] = max(0.0, ref[:, 1].min() - w, w - ref[:, 1].max()) / float(params["scale"][0])
        return out


class DL:
    """End-effector stall: sustained low Cartesian motion despite continued commanded motion.

    Over the last ``window`` chunks, the share of the eef motion that the commanded translations should
    have produced (the successful runs' least-squares gain from commanded to actual displacement) and
    did not: near 1 when the arm is jammed against something while the policy keeps pushing. Windows
    with little commanded motion (below the successful runs' 25th percentile) score 0."""

    name = "dl"
    version = 1
    window = 3

    @staticmethod
    def _motion(tr: Trajectory) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        cmd = np.linalg.norm(tr.chunks[:, :, :3].sum(1), axis=1)
        act = np.linalg.norm(np.diff(tr.states[:, EEF], axis=0), axis=1)[: tr.n_chunks]
        return cmd, act

    def fit(self, trajs: list[Trajectory]) -> Params:
        cmd, act = (np.concatenate(x) for x in zip(*(self._motion(tr) for tr in trajs), strict=True))
        gain = float((cmd * act).sum() / max((cmd**2).sum(), 1e-12))
        return {"gain": np.asarray([gain]), "min_cmd": np.asarray([np.percentile(cmd, 25)])}

    def scores(self, params: Params, traj: Trajectory, start: int = 0) -> NDArray[np.float64]:
        cmd, act = self._motion(traj)
        gain, floor = float(params["gain"][0]), float(params["min_cmd"][0])
        out = np.zeros(max(0, traj.n_chunks - start))
        for i, k in enumerate(range(start, traj.n_chunks)):
            lo = max(0, k - self.window + 1)
            want = gain * cmd[lo : k + 1].sum()
            if cmd[lo : k + 1].sum() >= self.window * floor and want > 0:
                out[i] = (want - act[lo : k + 1].sum()) / want
        return out


class TaskTop4:
    """Task-progress consistency (the paper names it only; this definition is ours).

    The task progress that the proprio state suggests, the mean progress (chunk / episode length) of its
    4 nearest states among this task's successful trajectories (eef position and gripper opening,
    standardised), against the progress the episode should have by now (chunks so far over the task's
    median successful length, at most 1). A pushed or stuck arm looks like an earlier (or another)
    phase of the task than the clock says."""

    name = "tasktop4"
    version = 1
    k = 4

    @staticmethod
    def _z(states: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.concatenate([states[:, EEF], _width(states)[:, None]], 1)

    def _rows(self, tr: Trajectory) -> NDArray[np.float64]:
        prog = np.arange(len(tr.states), dtype=np.float64) / max(1, tr.n_chunks)
        return np.concatenate([self._z(tr.states), prog[:, None]], 1)

    def fit(self, trajs: list[Trajectory]) -> Params:
        bank, task = _per_task_bank(trajs, self._rows)
        tasks = sorted(set(task.tolist()))
        lengths = np.asarray([[t, np.median([tr.n_chunks for tr in trajs if tr.task == t])] for t in tasks])
        return {"bank": bank, "bank_task": task, "scale": _scale(bank[:, :-1]), "lengths": lengths}

    def scores(self, params: Params, traj: Trajectory, start: int = 0) -> NDArray[np.float64]:
        bank = _task_rows(params, traj.task, "bank")
        length = float(params["lengths"][params["lengths"][:, 0] == traj.task][0, 1])
        z = self._z(traj.states[1 + start : traj.n_chunks + 1]) / params["scale"]
        d = np.linalg.norm(z[:, None, :] - bank[None, :, :-1] / params["scale"], axis=2)
        near = np.argsort(d, axis=1)[:, : self.k]
        seems = bank[near, -1].mean(1)
        clock = np.minimum(1.0, np.arange(1 + start, traj.n_chunks + 1) / max(length, 1.0))
        return np.abs(seems - clock)


class Consistency:
    """Motion consistency: repeated sign reversals of the commanded translation over the last
    ``window`` chunks, consecutive actions across chunk boundaries included, as the share of the
    commanded motion's energy that reverses (0: a smooth reach, 1: every action undoes the last)."""

    name = "consistency"
    version = 1
    window = 2

    def fit(self, trajs: list[Trajectory]) -> Params:
        return {}  # scale-free; only its threshold is calibrated

    def scores(self, params: Params, traj: Trajectory, start: int = 0) -> NDArray[np.float64]:
        out = np.zeros(max(0, traj.n_chunks - start))
        for i, k in enumerate(range(start, traj.n_chunks)):
            u = traj.chunks[max(0, k - self.window + 1) : k + 1, :, :3].reshape(-1, 3)
            if len(u) < 2:
                continue
            rev = np.maximum(0.0, -(u[1:] * u[:-1])).sum()
            out[i] = rev / max(float((u[1:] ** 2).sum() + (u[:-1] ** 2).sum()) / 2, 1e-9)
        return out


class KNNState:
    """State novelty: the distance from the proprio state (eef position, gripper opening, joints;
    standardised) to its nearest neighbour among this task's successful trajectories."""

    name = "knn-state"
    version = 1

    @staticmethod
    def _z(states: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.concatenate([states[:, EEF], _width(states)[:, None], states[:, JOINTS]], 1)

    def fit(self, trajs: list[Trajectory]) -> Params:
        bank, task = _per_task_bank(trajs, lambda tr: self._z(tr.states))
        return {"bank": bank, "bank_task": task, "scale": _scale(bank)}

    def scores(self, params: Params, traj: Trajectory, start: int = 0) -> NDArray[np.float64]:
        bank = _task_rows(params, traj.task, "bank") / params["scale"]
        z = self._z(traj.states[1 + start : traj.n_chunks + 1]) / params["scale"]
        return np.linalg.norm(z[:, None, :] - bank[None], axis=2).min(1)


METRICS: dict[str, Any] = {m.name: m for m in (TJ, GP, DL, TaskTop4, Consistency, KNNState)}

# enabled per suite, fixed before evaluation (App. B.2): Object TJ | GP | DL; the others
# TaskTop4 | GP | Consistency | KNN-State. Never chosen per failure type.
ENABLED: dict[str, tuple[str, ...]] = {
    "Object": ("tj", "gp", "dl"),
    "Spatial": ("tasktop4", "gp", "consistency", "knn-state"),
    "Goal": ("tasktop4", "gp", "consistency", "knn-state"),
    "Long": ("tasktop4", "gp", "consistency", "knn-state"),
}


def make_metric(name: str) -> Metric:
    if name not in METRICS:
        raise unknown_name_error("trigger metric", name, METRICS)
    return METRICS[name]()


def enabled_metrics(suite: str) -> tuple[str, ...]:
    if suite not in ENABLED:
        raise ValueError(f"suite {suite!r} has no enabled trigger metrics; known: {', '.join(ENABLED)}")
    return ENABLED[suite]
