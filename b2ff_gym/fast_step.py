"""A faster LIBERO / robosuite control step: bitwise identical to LIBERO's own (``exact``), or ``split``.

One robosuite control step (``MujocoEnv.step``, 25 substeps at 20 Hz) runs, per substep,
``sim.forward()``, the controller's ``update()`` (a second ``sim.forward()``), then ``mj_step`` (a third
forward plus the integration), and updates every observable. The physics proper is one forward and one
integration. :func:`install` replaces, on one env *instance*, only what can be shown to give the same
bits, and leaves LIBERO's classes untouched (raw LIBERO stays available for comparison):

* **No repeated position/velocity stages.** Within a substep, qpos, qvel, act, mocap and the model are
  not written between the step's own forward (F1), the controller's forward (F2) and the forward inside
  ``mj_step`` (F3): the controller only reads kinematics, then writes ``ctrl``. MuJoCo's position and
  velocity stages (kinematics, collision, mass matrix, constraint rows, passive forces, position and
  velocity sensors) are functions of exactly those inputs, so F2 and F3 would recompute bits they
  already have. F2 becomes ``mj_forwardSkip(mjSTAGE_VEL)`` and ``mj_step`` becomes ``mj_checkPos`` +
  ``mj_checkVel`` + ``mj_step2`` (MuJoCo's ``mj_step1``/``mj_step2`` split; ``mj_step1`` is the part
  already done). One exception makes this conditional: a forward writes its normalised quaternions back
  into qpos, and normalising an already normalised quaternion can move its last bit (measured: a few
  % of substeps), after which the full forward computes other kinematics. Each skip therefore first
  checks, with MuJoCo's own ``mj_normalizeQuat`` on a copy, that the forward would leave qpos as it is,
  and that qpos/qvel/act/mocap are byte for byte what the last full forward saw; otherwise the full call
  runs (and becomes the reference for F3). The acceleration stage (actuation, constraint solver,
  acceleration sensors) still runs in each of F1, F2 and F3: it depends on ``ctrl`` and on the solver's
  warm start, which each forward rewrites, so dropping one would change the last bits.
* **Lean controller.** ``Controller.update`` looked the eef site up by name twice and computed the site
  Jacobian four times; now one ``mj_jacSite`` fills both halves (each half is computed independently of
  the other) into reused buffers that are only read through copies. ``torque_limits`` /
  ``action_limits`` / ``action_dim`` (recomputed from the model on every substep) are read once per
  binding: they depend only on actuator ranges and controller limits, which a built model never
  changes. On the substeps between policy steps, ``SingleArm.control`` and
  ``OperationalSpaceController.run_controller`` (fixed impedance, no interpolators: LIBERO's
  configuration; anything else keeps robosuite's methods) run as the same numpy operations on the same
  operands in the same order, without the defensive copies and property lookups; policy steps (new goal,
  history buffers) run robosuite's own ``control``.
* **Observables updated lazily.** Every observable adds ``model_timestep`` to its timer on each substep
  and samples once per period. When all enabled observables share one timer state (LIBERO's do: same
  rate, no delay), the timer is advanced once per substep in Python and robosuite's update loop runs
  only on the substeps where they sample or wrap; before that, and at the end of the step, every timer
  is set to the float it would have reached by the same sequence of additions, so ``snapshot()`` sees
  exactly LIBERO's timers. A group that is not uniform uses robosuite's loop on every substep.

``physics="split"`` (:meth:`FastStep.set_physics`) drops bitwise identity for one forward per substep:
``mj_step1`` (position and velocity stages) -> the controller on them -> ``mj_step2`` (actuation, the
constraint solve, integration), MuJoCo's documented pattern for a controller. The controller's own
forward becomes none, and between policy steps robosuite's OSC law, the torque limits and the Panda
gripper's ramp run as one compiled call (:mod:`b2ff_gym.osc`); policy steps run robosuite's own
``control``. The physics and the control law are the same; the bits differ where exact's extra solves
moved the solver's warm start (``tests/b2ff_gym/test_split_step.py`` bounds each difference). Integrators
without the split (RK4) refuse it. Injections, restores and ``set_init_state`` call ``sim.forward``
outside a substep and keep full forwards.

Nothing is cached across calls of ``step`` except the per-model constants, and those are bound to the
controller and sim objects they were read from: robosuite builds a new controller on every reset (and a
new sim on a hard reset), and every step re-binds when the objects changed. So restore, ``render_state``,
injections and task switches need no invalidation. Exactness is claimed for the pinned physics (mujoco
2.3.7) and checked step by step against LIBERO's own step by ``tests/b2ff_gym/test_fast_step.py`` (a CI
sample) and ``benchmarks/fast_step_identity.py`` (at scale); README "Physics" says what holds on 3.x.
"""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np
from robosuite.controllers.osc import OperationalSpaceController
from robosuite.models.grippers.panda_gripper import PandaGripper
from robosuite.utils.control_utils import nullspace_torques, opspace_matrices, orientation_error

from b2ff_gym.osc import osc_hold
from b2ff_gym.physics import PHYSICS

SPLIT_CONTROLLERS = ("compiled", "robosuite")
# LIBERO's BDDLBaseDomain._pre_action only calls robosuite's RobotEnv._pre_action (robot.control per robot)
_STOCK_PRE_ACTIONS = ("RobotEnv._pre_action", "BDDLBaseDomain._pre_action")
_SKIP_POS_VEL = int(mujoco.mjtStage.mjSTAGE_VEL)
_SPLIT_INTEGRATORS = (int(mujoco.mjtIntegrator.mjINT_EULER), int(mujoco.mjtIntegrator.mjINT_IMPLICIT))


class FastStep:
    """The fast path installed on one robosuite env (``ControlEnv.env``); see the module docstring."""

    def __init__(self, env: Any, physics: str = "exact", split_controller: str = "compiled") -> None:
        if split_controller not in SPLIT_CONTROLLERS:
            raise ValueError(f"split_controller {split_controller!r} is not one of {', '.join(SPLIT_CONTROLLERS)}")
        self.env = env
        self.n_substeps = int(env.control_timestep / env.model_timestep)
        self.stats = {"substeps": 0, "skipped_forwards": 0, "split_steps": 0, "fallbacks": 0, "observable_loops": 0}
        self.physics = "exact"
        self.split_controller = split_controller  # "robosuite": split's step order with exact's controller code
        self.substep_hook: Any = None  # called with this object after every substep (tests, benchmarks)
        self._in_substep = False
        self._hold: Any = None  # split: this control step's compiled control (``_holder``)
        self._f1: tuple[bytes, bytes] | None = None
        self._f1_stable = False  # the reference qpos is known to survive MuJoCo's re-normalisation
        self._orig_env_step = env.step
        self._orig_update_observables = env._update_observables
        self.sim: Any = None
        env.step = self.step
        self._bind()
        self.set_physics(physics)

    def set_physics(self, physics: str) -> None:
        """Switch between ``exact`` (bitwise LIBERO's step) and ``split`` (one forward per substep)."""
        if physics not in PHYSICS:
            raise ValueError(f"physics {physics!r} is not one of {', '.join(PHYSICS)}")
        if physics == "split" and not self.split_ok:
            raise ValueError(
                f"physics='split' needs MuJoCo's mj_step1/mj_step2 split, which this model's integrator "
                f"({mujoco.mjtIntegrator(int(self.model.opt.integrator)).name}) does not have: use physics='exact'"
            )
        self.physics = physics

    def _bind(self) -> None:
        """(Re)attach to the env's current sim and robots. robosuite builds a new controller on every
        reset and a new sim on a hard reset; each step checks identities and re-binds, so nothing cached
        refers to an object the env no longer uses."""
        env = self.env
        if env.sim is not self.sim:
            self.sim = env.sim
            self.model, self.data = env.sim.model._model, env.sim.data._data
            self.split_ok = int(self.model.opt.integrator) in _SPLIT_INTEGRATORS
            if self.physics == "split" and not self.split_ok:
                self.set_physics("split")  # raises, naming the integrator
            self.sim.forward = self.forward
            self.sim.step = self.sim_step
        for robot in env.robots:
            if _RobotBinding.current(robot) is None:
                _RobotBinding(robot)

    # ------------------------------------------------------------------ MuJoCo calls
    def _inputs(self) -> tuple[bytes, bytes]:
        # Raw bytes: a bitwise comparison (stricter than ==, which equates -0.0 and 0.0), and cheap.
        d = self.data
        return d.qpos.tobytes(), d.qvel.tobytes() + d.act.tobytes() + d.mocap_pos.tobytes() + d.mocap_quat.tobytes()

    def _set_reference(self) -> None:
        """The state a full forward just computed the position/velocity stages for."""
        self._f1, self._f1_stable = self._inputs(), False

    def _unchanged(self) -> bool:
        """True when a forward now would see bitwise the inputs F1 saw: qpos/qvel/act/mocap as F1 left
        them, and quaternions that MuJoCo's forward would not re-normalise (it writes the normalised
        quaternions back into qpos, and normalising an already normalised one can move its last bit)."""
        if self._f1 is None or self._inputs() != self._f1:
            return False
        if not self._f1_stable:  # qpos is the reference's: its normalisation needs checking once
            q = self.data.qpos.copy()
            mujoco.mj_normalizeQuat(self.model, q)
            self._f1_stable = q.tobytes() == self._f1[0]
        return self._f1_stable

    def forward(self) -> None:
        """``sim.forward()``: F2 of a substep skips the position/velocity stages F1 computed; under
        ``split`` the controller's forward is none at all (``mj_step1`` just computed what it reads)."""
        if self._in_substep and self.physics == "split":
            return
        if self._in_substep and self._unchanged():
            mujoco.mj_forwardSkip(self.model, self.data, _SKIP_POS_VEL, 0)
            self.stats["skipped_forwards"] += 1
        else:
            mujoco.mj_forward(self.model, self.data)
            if self._in_substep:  # the stages mj_step would recompute are now this forward's
                self._set_reference()

    def sim_step(self, with_udd: bool = True) -> None:
        """``sim.step()``: ``mj_step`` = checkPos, checkVel, forward, checkAcc, integrate; with the
        position/velocity stages already computed for this state that is checkPos, checkVel, mj_step2."""
        m, d = self.model, self.data
        if not (self._in_substep and self.split_ok and self._unchanged()):
            self.stats["fallbacks"] += 1
            mujoco.mj_step(m, d)
            return
        mujoco.mj_checkPos(m, d)
        mujoco.mj_checkVel(m, d)
        if self._inputs() != self._f1:
            # The checks reset a diverged state: recompute everything from it, as mj_step's own forward
            # would (its checks now pass, so calling mj_step repeats nothing).
            self.stats["fallbacks"] += 1
            mujoco.mj_step(m, d)
            return
        mujoco.mj_step2(m, d)
        self.stats["split_steps"] += 1

    # ------------------------------------------------------------------ the control step
    def _substep_exact(self, action: Any, policy_step: bool) -> None:
        mujoco.mj_forward(self.model, self.data)  # F1 = sim.forward()
        self._set_reference()
        self._in_substep = True
        try:
            self.env._pre_action(action, policy_step)  # controller: F2 via self.forward
            self.sim_step()
        finally:
            self._in_substep = False
            self._f1 = None

    def _substep_split(self, action: Any, policy_step: bool) -> None:
        """``mj_step1`` (position and velocity stages), the controller on them, ``mj_step2`` (actuation,
        acceleration, constraint solve, integration): MuJoCo's documented pattern for a controller."""
        mujoco.mj_step1(self.model, self.data)
        if self._hold is not None and not policy_step:
            self._hold()
        else:
            self._in_substep = True
            try:
                self.env._pre_action(action, policy_step)
            finally:
                self._in_substep = False
            if policy_step:
                self._hold = self._holder(action)
        mujoco.mj_step2(self.model, self.data)
        self.stats["split_steps"] += 1

    def _holder(self, action: Any) -> Any:
        """The compiled per-substep control of this control step (``_osc_holder``), where it applies: one
        robot with the lean binding, robosuite's ``_pre_action`` (LIBERO's only calls it), and
        ``split_controller="compiled"``; else None (robosuite's path on every substep)."""
        env = self.env
        if self.split_controller != "compiled" or len(env.robots) != 1:
            return None
        if type(env)._pre_action.__qualname__ not in _STOCK_PRE_ACTIONS:
            return None
        b = _RobotBinding.current(env.robots[0])
        if b is None or b.holder is None:
            return None
        return b.holder(np.asarray(action)[: env.robots[0].action_dim])

    def step(self, action: Any) -> tuple[Any, float, bool, dict]:
        """``BDDLBaseDomain.step`` -> ``MujocoEnv.step`` with the shortcuts above (same call order)."""
        env = self.env
        if env.viewer is not None:  # on-screen viewers (not used by b2ff) keep LIBERO's step
            if self.physics == "split":
                raise RuntimeError("physics='split' does not run with an on-screen viewer: use physics='exact'")
            return self._orig_env_step(action)
        if env.action_dim == 4 and len(action) > 4:  # BDDLBaseDomain.step: OSC_POSITION conversion
            action = np.concatenate((np.array(action)[:3], np.array(action)[-1:]), axis=-1)
        if env.done:
            raise ValueError("executing action in terminated episode")
        self._bind()
        env.timestep += 1
        substep = self._substep_split if self.physics == "split" else self._substep_exact
        self._hold = None
        obs_group = _ObservableGroup.of(env)
        policy_step = True
        for _ in range(self.n_substeps):
            substep(action, policy_step)
            self.stats["substeps"] += 1
            if self.substep_hook is not None:
                self.substep_hook(self)
            if obs_group is None:
                self._orig_update_observables()
                self.stats["observable_loops"] += 1
            elif obs_group.tick():
                self._orig_update_observables()
                self.stats["observable_loops"] += 1
                obs_group.reload()
                if not obs_group.uniform():
                    obs_group = None
            policy_step = False
        if obs_group is not None:
            obs_group.flush()
        env.cur_time += env.control_timestep
        reward, done, info = env._post_action(action)
        obs = env._get_observations()
        done = env._check_success()  # BDDLBaseDomain.step
        return obs, reward, done, info


class _ObservableGroup:
    """The enabled observables of an env when they all share one timer state (see module docstring)."""

    def __init__(self, env: Any, members: list[Any]) -> None:
        self.members = members
        self.dt = env.model_timestep
        self.reload()

    @classmethod
    def of(cls, env: Any) -> _ObservableGroup | None:
        members = [o for o in env._observables.values() if o._enabled]
        if not members:
            return None
        group = cls(env, members)
        return group if group.uniform() else None

    def reload(self) -> None:
        o = self.members[0]
        self.t = o._time_since_last_sample
        self.sampled = o._sampled
        self.delay = o._current_delay
        self.period = o._sampling_timestep

    def uniform(self) -> bool:
        key = (self.t, self.sampled, self.delay, self.period)
        return all(
            (o._time_since_last_sample, o._sampled, o._current_delay, o._sampling_timestep) == key
            and type(o._time_since_last_sample) is type(self.t)
            for o in self.members
        )

    def tick(self) -> bool:
        """Advance the shared timer by one substep; True (timers written back, nothing advanced) when
        this substep samples or wraps, so that the real update loop must run."""
        t = self.t + self.dt
        if (not self.sampled and self.period - self.delay >= t) or t >= self.period:
            self.flush()
            return True
        self.t = t
        return False

    def flush(self) -> None:
        for o in self.members:
            o._time_since_last_sample = self.t


_FAST_ROBOT_CLASSES: dict[type, type] = {}


def _fast_robot_class(cls: type) -> type:
    """``cls`` with ``torque_limits`` / ``action_limits`` / ``action_dim`` read from the robot's binding:
    pure functions of the model's actuator ranges and the controller's limits, which a built model
    never changes, read once per binding instead of on every substep."""
    if getattr(cls, "_b2ff_fast", False):
        return cls
    if cls not in _FAST_ROBOT_CLASSES:

        def cached(name: str) -> property:
            orig = getattr(cls, name)

            def get(self: Any) -> Any:
                b = _RobotBinding.current(self)
                return orig.fget(self) if b is None else b.constants[name]

            return property(get)

        names = ("torque_limits", "action_limits", "action_dim")
        _FAST_ROBOT_CLASSES[cls] = type(cls.__name__, (cls,), {"_b2ff_fast": True, **{n: cached(n) for n in names}})
    return _FAST_ROBOT_CLASSES[cls]


class _RobotBinding:
    """One robot's controller and sim with the lean methods attached (see the module docstring)."""

    def __init__(self, robot: Any) -> None:
        robot.__dict__.pop("_b2ff_binding", None)
        robot.__dict__.pop("control", None)
        orig_cls = type(robot)
        robot.__class__ = _fast_robot_class(orig_cls)
        self.controller, self.sim = robot.controller, robot.sim
        # computed by robosuite's own properties, with no binding in place yet
        self.constants = {n: getattr(robot, n) for n in ("torque_limits", "action_limits", "action_dim")}
        c = self.controller
        kin = _Kinematics(c)
        c.update = _controller_update(c, kin)
        lean = (
            isinstance(c, OperationalSpaceController)
            and c.interpolator_pos is None
            and c.interpolator_ori is None
            and type(c).run_controller is OperationalSpaceController.run_controller
            and type(c).torque_compensation is OperationalSpaceController.torque_compensation
            and robot.has_gripper
            and getattr(type(robot).control, "__qualname__", "") == "SingleArm.control"
            and c.impedance_mode == "fixed"
        )
        self.holder = None
        if lean:
            limits = self.constants["torque_limits"]
            robot.control = _robot_control(robot, robot.control, limits)
            if type(robot.gripper).format_action is PandaGripper.format_action:
                self.holder = _osc_holder(robot, kin, limits)
        robot._b2ff_binding = self

    @staticmethod
    def current(robot: Any) -> _RobotBinding | None:
        """The robot's binding if it still refers to the robot's controller and sim, else None."""
        b = robot.__dict__.get("_b2ff_binding")
        return b if b is not None and b.controller is robot.controller and b.sim is robot.sim else None


class _Kinematics:
    """The eef site id and the scratch buffers the controller's kinematics are read into: filled by
    ``mj_jacSite`` / ``mj_fullM`` and only read through copies (or by the compiled law, which copies)."""

    def __init__(self, c: Any) -> None:
        sim = c.sim
        self.model, self.data = sim.model._model, sim.data._data
        self.sid = sim.model.site_name2id(c.eef_name)
        nv = self.model.nv
        self.jacp, self.jacr = np.zeros((3, nv)), np.zeros((3, nv))
        self.full_m = np.zeros((nv, nv))
        # mujoco < 3.2: mj_fullM(m, dst, qM); later: mj_fullM(m, d, dst) (LIBERO-PRO patches robosuite so)
        self._new_full_m = not hasattr(self.data, "qM")

    def jacobians(self) -> None:
        mujoco.mj_jacSite(self.model, self.data, self.jacp, self.jacr, self.sid)

    def full_inertia(self) -> None:
        if self._new_full_m:
            mujoco.mj_fullM(self.model, self.data, self.full_m)
        else:
            mujoco.mj_fullM(self.model, self.full_m, self.data.qM)


def _controller_update(c: Any, kin: _Kinematics):
    """robosuite ``Controller.update`` with the eef site id looked up once and one ``mj_jacSite`` call
    for both Jacobian halves (``mj_jacSite`` fills each half from the same ``cdof`` independently)."""
    sim = c.sim
    data, sid, jacp, jacr, full_m = kin.data, kin.sid, kin.jacp, kin.jacr, kin.full_m
    # Index lists: fancy indexing copies, as robosuite's np.array(...[index]) does.
    qpos_index, qvel_index = list(c.qpos_index), list(c.qvel_index)

    def update(force: bool = False) -> None:
        if c.new_update or force:
            sim.forward()
            c.ee_pos = np.array(data.site_xpos[sid])
            c.ee_ori_mat = np.array(data.site_xmat[sid].reshape([3, 3]))
            kin.jacobians()
            qvel = data.qvel
            c.ee_pos_vel = np.dot(jacp, qvel)
            c.ee_ori_vel = np.dot(jacr, qvel)
            c.joint_pos = data.qpos[qpos_index]
            c.joint_vel = qvel[qvel_index]
            c.J_pos = jacp[:, qvel_index]
            c.J_ori = jacr[:, qvel_index]
            c.J_full = np.concatenate([c.J_pos, c.J_ori])  # = np.vstack of two 2-D arrays
            kin.full_inertia()
            c.mass_matrix = full_m[qvel_index, :][:, qvel_index]
            c.new_update = False

    return update


def _osc_holder(robot: Any, kin: _Kinematics, torque_limits: tuple[np.ndarray, np.ndarray]):
    """``split``'s control on the substeps between policy steps (``SingleArm.control`` with no new goal
    and no history buffers, a Panda gripper): robosuite's OSC law, the torque limits and the gripper's
    ramp as one compiled call (:func:`b2ff_gym.osc.osc_hold`) on the kinematics ``mj_step1`` just
    computed. ``holder(action)`` binds one control step's goal and gripper action and returns the
    per-substep call. The controller's cached kinematics (``ee_pos``, ``J_full``...) stay as the policy
    step left them: nothing reads them before the next policy step recomputes them."""
    c, gripper = robot.controller, robot.gripper
    data, sid = kin.data, kin.sid
    qpos_index = np.asarray(c.qpos_index, np.int64)
    qvel_index = np.asarray(c.qvel_index, np.int64)
    low, high = (np.ascontiguousarray(x, np.float64) for x in torque_limits)
    arm_idx = np.asarray(robot._ref_joint_actuator_indexes, np.int64)
    grip, bias, weight = _gripper_map(robot)
    grip_idx = np.asarray(grip, np.int64)
    cdim, adim = c.control_dim, robot.action_dim

    def holder(action: Any) -> Any:
        assert len(action) == adim, f"environment got invalid action dimension -- expected {adim}, got {len(action)}"
        # PandaGripper.format_action's increment, by its own expression
        step = np.array([-1.0, 1.0]) * gripper.speed * np.sign(action[cdim:])
        gripper.current_action = np.array(gripper.current_action, np.float64)  # advanced in place below
        goal = tuple(np.ascontiguousarray(x, np.float64) for x in (c.goal_pos, c.goal_ori, c.kp, c.kd, c.initial_joint))
        # MuJoCo's arrays are views of mjData's buffers, which mj_step1 rewrites in place: bound once
        args = (
            kin.full_m, kin.jacp, kin.jacr, data.qpos, data.qvel, data.qfrc_bias, qpos_index, qvel_index,
            data.site_xpos[sid], data.site_xmat[sid].reshape(3, 3), *goal, bool(c.uncoupling), low, high,
            data.ctrl, arm_idx, grip_idx, bias, weight, gripper.current_action, step,
        )  # fmt: skip
        model, jacp, jacr, full_inertia = kin.model, kin.jacp, kin.jacr, kin.full_inertia
        jac_site = mujoco.mj_jacSite

        def hold() -> None:
            jac_site(model, data, jacp, jacr, sid)
            full_inertia()
            robot.torques = osc_hold(*args)
            c.new_update = True

        return hold

    return holder


def _osc_torques(c: Any) -> np.ndarray:
    """``OperationalSpaceController.run_controller`` for fixed impedance without interpolators: the same
    numpy operations on the same operands in the same order, minus the defensive copies."""
    c.update()
    ori_error = orientation_error(c.goal_ori, c.ee_ori_mat)
    desired_force = np.multiply(c.goal_pos - c.ee_pos, c.kp[0:3]) + np.multiply(-c.ee_pos_vel, c.kd[0:3])
    desired_torque = np.multiply(ori_error, c.kp[3:6]) + np.multiply(-c.ee_ori_vel, c.kd[3:6])
    lambda_full, lambda_pos, lambda_ori, nullspace_matrix = opspace_matrices(c.mass_matrix, c.J_full, c.J_pos, c.J_ori)
    if c.uncoupling:
        decoupled_wrench = np.concatenate([np.dot(lambda_pos, desired_force), np.dot(lambda_ori, desired_torque)])
    else:
        decoupled_wrench = np.dot(lambda_full, np.concatenate([desired_force, desired_torque]))
    c.torques = np.dot(c.J_full.T, decoupled_wrench) + c.torque_compensation
    c.torques += nullspace_torques(c.mass_matrix, nullspace_matrix, c.initial_joint, c.joint_pos, c.joint_vel)
    c.new_update = True  # Controller.run_controller
    return c.torques


def _gripper_map(robot: Any) -> tuple[list[int], np.ndarray, np.ndarray]:
    """The gripper's actuator ids and their ctrlrange bias / weight (robosuite ``grip_action``'s own
    expressions): constants of the model."""
    sim = robot.sim
    idx = [sim.model.actuator_name2id(a) for a in robot.gripper.actuators]
    ctrl_range = sim.model.actuator_ctrlrange[idx]
    return idx, 0.5 * (ctrl_range[:, 1] + ctrl_range[:, 0]), 0.5 * (ctrl_range[:, 1] - ctrl_range[:, 0])


def _robot_control(robot: Any, original: Any, torque_limits: tuple[np.ndarray, np.ndarray]):
    """``SingleArm.control`` for the substeps between policy steps (no new goal, no history buffers);
    policy steps run robosuite's own method. Gripper actuator ids and their ctrlrange bias/weight are
    constants of the model, computed once with robosuite's own expressions."""
    c, gripper, sim = robot.controller, robot.gripper, robot.sim
    ctrl = sim.data._data.ctrl
    cdim, adim = c.control_dim, robot.action_dim
    low, high = torque_limits
    arm_idx = robot._ref_joint_actuator_indexes
    grip_idx, bias, weight = _gripper_map(robot)

    def control(action: Any, policy_step: bool = False) -> None:
        if policy_step or robot.controller is not c:
            return original(action, policy_step=policy_step)
        assert len(action) == adim, f"environment got invalid action dimension -- expected {adim}, got {len(action)}"
        robot.torques = np.clip(_osc_torques(c), low, high)
        ctrl[grip_idx] = bias + weight * gripper.format_action(action[cdim:])
        ctrl[arm_idx] = robot.torques

    return control


def install(raw_env: Any, physics: str = "exact") -> FastStep:
    """Install the fast step on a LIBERO ``ControlEnv`` (or a robosuite env); returns the handle."""
    env = getattr(raw_env, "env", raw_env)
    existing = getattr(env, "_b2ff_fast_step", None)
    if existing is not None:
        existing.set_physics(physics)
        return existing
    fast = FastStep(env, physics)
    env._b2ff_fast_step = fast
    return fast
