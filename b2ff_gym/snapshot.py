"""Exact snapshot / restore of a running LIBERO (robosuite) episode.

``set_init_state`` alone does not restore a mid-episode state: measured here, two branches from it
diverged by up to 1.03. The future of a robosuite step also depends on the MuJoCo integration state
(``mj_getState(mjSTATE_INTEGRATION)``: time, qpos, qvel, act, warm-start, ctrl, applied forces,
mocap), the OSC controller's goal and cached kinematics, the gripper's current action, the robot's
history buffers, the observables' sampling timers and the env timestep. We capture all of them as
plain numpy data (picklable), so a restore followed by the same actions is bitwise identical.
"""

from __future__ import annotations

import copy
import numbers
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from b2ff_gym import npz_tree
from b2ff_gym.failures import FailureSpec

# mujoco is imported where a sim is touched: the protocol and helpers here are imported by modules that
# a serving box loads without a simulator (README "Install").
_STATE_SPEC_NAME = "mjSTATE_INTEGRATION"
_OBSERVABLE_FIELDS = ("_time_since_last_sample", "_current_delay", "_current_observed_value", "_sampled")
_ENV_FIELDS = ("timestep", "cur_time", "done")


@dataclass(frozen=True)
class SimSnapshot:
    """Picklable state of one raw LIBERO env (no references to live objects)."""

    mj_state: np.ndarray  # (mj_stateSize,) float64, mjSTATE_INTEGRATION
    site_rgba: np.ndarray  # LIBERO toggles visualization sites (e.g. a lit burner) in the model
    controller: dict[str, Any]
    robot: dict[str, Any]
    gripper_action: np.ndarray
    observables: dict[str, tuple[Any, ...]]
    env_fields: dict[str, Any]
    extra: dict[str, Any] = field(default_factory=dict)  # owner's own bookkeeping (B2FFLiberoEnv)
    # LIBERO places fixtures (stove, cabinet...) by writing model.body_pos / body_quat at reset
    body_pos: np.ndarray | None = None
    body_quat: np.ndarray | None = None


# a snapshot is an npz_tree (the recovery-entry cache stores them without pickle); robosuite's history
# buffers are named, not imported (robosuite loads when an env is made)
npz_tree.register(SimSnapshot)
npz_tree.register(FailureSpec)
for _name in ("RingBuffer", "DeltaBuffer", "DelayBuffer"):
    npz_tree.register_by_name(f"robosuite.utils.buffers:{_name}")


@runtime_checkable
class Snapshotable(Protocol):
    """An env whose episode can be saved and resumed exactly: ``restore(snapshot())`` followed by the
    same actions gives bitwise the same future (``B2FFLiberoEnv``; the tests' fake env). The harness
    needs it for shared-prefix branching and the candidate oracle."""

    def snapshot(self) -> Any: ...

    def restore(self, snap: Any) -> tuple[Any, dict[str, Any]]:
        """Back to ``snap``; returns the (obs, info) of the moment it was taken."""
        ...


def find_snapshotable(env: Any) -> Snapshotable:
    """``env`` itself or the first env under its Gymnasium wrappers (``.env`` chain) that is
    ``Snapshotable``: ``gym.make`` wraps the env in OrderEnforcing and friends, which do not forward
    ``snapshot``. Wrappers above it keep their own state (a restore does not rewind them)."""
    e = env
    while e is not None:
        if isinstance(e, Snapshotable):
            return e
        e = getattr(e, "env", None)
    raise TypeError(
        f"{type(env).__name__} (and the envs it wraps) has no snapshot()/restore(): shared-prefix branching "
        "and the candidate oracle need a Snapshotable env (b2ff_gym.snapshot.Snapshotable)"
    )


def _is_plain(value: Any) -> bool:
    if value is None or isinstance(value, (np.ndarray, numbers.Number, bool, str)):
        return True
    # robosuite's Delta/RingBuffer hold only numpy arrays and ints
    return type(value).__module__.startswith("robosuite.utils.buffers")


def _plain_vars(obj: Any) -> dict[str, Any]:
    return {k: copy.deepcopy(v) for k, v in vars(obj).items() if _is_plain(v)}


def _set_vars(obj: Any, values: dict[str, Any]) -> None:
    for k, v in values.items():
        setattr(obj, k, copy.deepcopy(v))


def capture(raw_env: Any) -> SimSnapshot:
    """Snapshot of a LIBERO ``ControlEnv`` (its ``.env`` is the robosuite env)."""
    import mujoco

    spec = getattr(mujoco.mjtState, _STATE_SPEC_NAME)
    env = raw_env.env
    model, data = env.sim.model._model, env.sim.data._data
    state = np.empty(mujoco.mj_stateSize(model, spec), dtype=np.float64)
    mujoco.mj_getState(model, data, state, spec)
    robot = env.robots[0]
    return SimSnapshot(
        mj_state=state,
        site_rgba=model.site_rgba.copy(),
        controller=_plain_vars(robot.controller),
        robot=_plain_vars(robot),
        gripper_action=np.array(robot.gripper.current_action, copy=True),
        observables={
            name: tuple(copy.deepcopy(getattr(obs, f)) for f in _OBSERVABLE_FIELDS)
            for name, obs in env._observables.items()
        },
        env_fields={f: getattr(env, f) for f in _ENV_FIELDS},
        body_pos=model.body_pos.copy(),
        body_quat=model.body_quat.copy(),
    )


def restore(raw_env: Any, snap: SimSnapshot) -> None:
    """Put ``raw_env`` back into exactly the state of ``snap`` (same task model required)."""
    import mujoco

    spec = getattr(mujoco.mjtState, _STATE_SPEC_NAME)
    env = raw_env.env
    model, data = env.sim.model._model, env.sim.data._data
    if snap.mj_state.shape != (mujoco.mj_stateSize(model, spec),):
        raise ValueError("snapshot was taken on a different MuJoCo model (task)")
    mujoco.mj_setState(model, data, snap.mj_state, spec)
    model.site_rgba[:] = snap.site_rgba
    if snap.body_pos is not None:
        model.body_pos[:] = snap.body_pos
        model.body_quat[:] = snap.body_quat
    # Recompute kinematics for rendering, then set the state again: mj_forward re-normalises the
    # free-joint quaternions in qpos and rewrites the solver warm-start, and either would make the
    # restored branch differ from the original in the last bits.
    mujoco.mj_forward(model, data)
    mujoco.mj_setState(model, data, snap.mj_state, spec)
    robot = env.robots[0]
    _set_vars(robot.controller, snap.controller)
    _set_vars(robot, snap.robot)
    robot.gripper.current_action = np.array(snap.gripper_action, copy=True)
    for name, values in snap.observables.items():
        obs = env._observables[name]
        for f, v in zip(_OBSERVABLE_FIELDS, values, strict=True):
            setattr(obs, f, copy.deepcopy(v))
    for f, v in snap.env_fields.items():
        setattr(env, f, v)
