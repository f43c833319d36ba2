"""``physics="split"`` (one forward per substep, ``b2ff_gym.fast_step``): the same physics and control law
as ``exact``, held to bounds written down before they were measured.

* The step order: with the solver's warm start disabled in both modes and exact's controller code in
  split, each control step of split from exact's state equals exact's bit for bit, except on steps where
  exact's fast path saw a quaternion whose re-normalisation would move a bit (and ran a full forward):
  counted (measured here: such steps are common in contact, 167 of 200, yet none differed).
* The controller: on the same states, split's compiled law (``b2ff_gym.osc``) writes the same gripper
  commands bit for bit and arm torques within a relative 1e-9 of robosuite's.
* With the warm start on, split's per-substep constraint solve (warm-started from the last substep's
  solution, not from exact's extra solves) gives qacc within sqrt(opt.tolerance) * (1 + |qacc|inf) of
  exact's, on the same state and controls (the Newton solver stops on a cost tolerance, and the cost is
  quadratic in qacc: sqrt of it is the scale its solutions may differ on).
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import pytest

from b2ff_gym import snapshot
from b2ff_gym.env import B2FFLiberoEnv
from b2ff_gym.expert import ScriptedExpert
from b2ff_gym.fast_step import _RobotBinding
from b2ff_gym.fast_step_check import sim_fingerprint, tree_diff

_STATE = mujoco.mjtState.mjSTATE_INTEGRATION
# robosuite pushes the eef force/torque sensors (acceleration stage) into a history buffer on policy
# steps; split reads them before its substep's solve, i.e. from the previous substep. Nothing reads it.
_NOT_COMPARED = "recent_ee_forcetorques"
OPTIONS = {"task_id": 2, "init_state_id": 0}  # Object: the expert grasps and carries (contact-rich)


def _fingerprint(env: B2FFLiberoEnv) -> dict:
    fp = sim_fingerprint(env)
    fp["snapshot"]["robot"] = {k: v for k, v in fp["snapshot"]["robot"].items() if k != _NOT_COMPARED}
    return fp


@pytest.fixture(scope="module")
def env():
    e = B2FFLiberoEnv("Object", obs_mode="state")
    yield e
    e.close()


def _no_warmstart(env: B2FFLiberoEnv, off: bool) -> None:
    opt = env.raw_env.env.sim.model._model.opt
    flag = int(mujoco.mjtDisableBit.mjDSBL_WARMSTART)
    opt.disableflags = (opt.disableflags | flag) if off else (opt.disableflags & ~flag)


@pytest.mark.slow
@pytest.mark.ci_slow
def test_split_step_order_is_exact_without_warm_start(env):
    env.reset(seed=0, options=OPTIONS)  # builds the model
    fast = env.raw_env.env._b2ff_fast_step
    fast.split_controller = "robosuite"
    renormalised, differ, steps, t, init = set(), set(), 200, 0, 0
    try:
        while t < steps:  # expert episodes (grasp, carry, place) until 200 control steps are compared
            env.reset(seed=0, options={**OPTIONS, "init_state_id": init})
            _no_warmstart(env, True)
            expert, done, init = ScriptedExpert(env), False, init + 1
            while not done and t < steps:
                a = expert.act()
                before = env.snapshot()
                stats = dict(fast.stats)
                *_, term, trunc, _ = env.step(a)
                done = term or trunc
                if fast.stats["skipped_forwards"] - stats["skipped_forwards"] < fast.n_substeps or (
                    fast.stats["fallbacks"] != stats["fallbacks"]
                ):
                    renormalised.add(t)
                after, want = env.snapshot(), _fingerprint(env)
                env.restore(before)
                env.set_physics("split")
                env.step(a)
                if tree_diff(want, _fingerprint(env), "step") is not None:
                    differ.add(t)
                env.set_physics("exact")
                env.restore(after)
                t += 1
    finally:
        _no_warmstart(env, False)
        fast.split_controller = "compiled"
        env.set_physics("exact")
    print(f"split vs exact: {len(differ)} of {steps} control steps differ; {len(renormalised)} re-normalised")
    assert differ <= renormalised, sorted(differ - renormalised)
    assert len(differ) <= steps // 10  # the exception stays one (measured: 0 of 200, 167 steps re-normalised)


@pytest.mark.slow
@pytest.mark.ci_slow
def test_compiled_controller_is_robosuites_law(env):
    env.reset(seed=0, options=OPTIONS)
    expert = ScriptedExpert(env)
    robot = env.raw_env.env.robots[0]
    data = env.raw_env.env.sim.data._data
    binding = _RobotBinding.current(robot)
    assert binding is not None and binding.holder is not None
    worst, n = 0.0, 0
    for _ in range(120):
        a = expert.act()
        if env.step(a)[2]:
            break
        mujoco.mj_forward(env.raw_env.env.sim.model._model, data)  # kinematics of this state, as mj_step1's
        robot.controller.new_update = True
        grip = np.array(robot.gripper.current_action)
        robot.control(a, policy_step=False)  # exact's controller: bitwise robosuite's
        want = data.ctrl.copy()
        robot.gripper.current_action = grip
        data.ctrl[:] = 0.0
        binding.holder(a)()  # split's compiled law
        got = data.ctrl.copy()
        arm = np.asarray(robot._ref_joint_actuator_indexes)
        rest = np.setdiff1d(np.arange(len(got)), arm)
        assert got[rest].tobytes() == want[rest].tobytes()  # gripper commands (and nothing else written)
        worst = max(worst, float(np.max(np.abs(got[arm] - want[arm])) / max(1e-12, np.max(np.abs(want[arm])))))
        n += 1
    print(f"compiled OSC vs robosuite: max relative torque difference {worst:.2e} over {n} states")
    assert worst <= 1e-9


@pytest.mark.slow
@pytest.mark.ci_slow
def test_split_constraint_solve_within_tolerance(env):
    env.reset(seed=0, options=OPTIONS)
    model, data = env.raw_env.env.sim.model._model, env.raw_env.env.sim.data._data
    fast = env.raw_env.env._b2ff_fast_step
    states, qaccs = [], []

    def record(_fast) -> None:  # after each exact substep: the state the next one starts from
        s = np.empty(mujoco.mj_stateSize(model, _STATE))
        mujoco.mj_getState(model, data, s, _STATE)
        states.append(s)
        qaccs.append(data.qacc.copy())

    expert = ScriptedExpert(env)
    fast.substep_hook = record
    try:
        for _ in range(80):
            if env.step(expert.act())[2]:
                break
    finally:
        fast.substep_hook = None
    bound = np.sqrt(model.opt.tolerance)
    scratch = mujoco.MjData(model)
    ctrl = np.empty(model.nu)
    worst = 0.0
    for k in range(len(states) - 1):  # substep k+1 from states[k], with the controls exact gave it
        mujoco.mj_setState(model, scratch, states[k + 1], _STATE)
        ctrl[:] = scratch.ctrl
        mujoco.mj_setState(model, scratch, states[k], _STATE)
        mujoco.mj_step1(model, scratch)
        scratch.ctrl[:] = ctrl
        mujoco.mj_step2(model, scratch)
        want = qaccs[k + 1]
        rel = float(np.max(np.abs(scratch.qacc - want)) / (1.0 + np.max(np.abs(want))))
        worst = max(worst, rel)
    print(f"split vs exact qacc: worst |dqacc|inf / (1 + |qacc|inf) = {worst:.2e} (bound {bound:.0e})")
    assert len(states) > 1000, len(states)
    assert worst <= bound


@pytest.mark.slow
@pytest.mark.ci_slow
def test_snapshots_carry_the_physics_mode(env):
    env.reset(seed=0, options=OPTIONS)
    snap = env.snapshot()
    assert snap.extra["physics"] == "exact"
    env.set_physics("split")
    try:
        with pytest.raises(ValueError, match="physics='exact' cannot be restored under physics='split'"):
            env.restore(snap)
        _, info = env.reset(seed=0, options=OPTIONS)
        assert info["physics"] == "split"
        obs, *_ = env.step(np.zeros(7))
        assert np.isfinite(obs["state"]).all()
        assert env.snapshot().extra["physics"] == "split"
    finally:
        env.set_physics("exact")
    old = dataclasses.replace(snap, extra={k: v for k, v in snap.extra.items() if k != "physics"})
    env.restore(old)  # a snapshot from before the option is exact's


def test_split_refuses_what_it_cannot_run():
    with pytest.raises(ValueError, match="physics 'rk4' is not one of exact, split"):
        B2FFLiberoEnv("Goal", physics="rk4")
    with pytest.raises(ValueError, match="runs on the fast step"):
        B2FFLiberoEnv("Goal", physics="split", fast_step=False)


@pytest.mark.slow
@pytest.mark.ci_slow
def test_split_refuses_an_integrator_without_a_split(env):
    env.reset(seed=0, options=OPTIONS)
    opt = env.raw_env.env.sim.model._model.opt
    old = opt.integrator
    opt.integrator = int(mujoco.mjtIntegrator.mjINT_RK4)
    fast = env.raw_env.env._b2ff_fast_step
    fast.sim = None  # re-read the integrator, as a rebuilt model would be
    try:
        with pytest.raises(ValueError, match="RK4"):
            fast._bind()
            env.set_physics("split")
    finally:
        opt.integrator = old
        fast.sim = None
        fast._bind()
    snapshot.capture(env.raw_env)  # the env still works
