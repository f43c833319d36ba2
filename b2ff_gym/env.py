"""``B2FFLiberoEnv``: real LIBERO tasks as a Gymnasium env, with one optional injected failure.

Paper Sec. 4.1 and App. E ("Failure-Injected LIBERO Benchmark"), App. B.1 (recovery entry).
"""

from __future__ import annotations

import copy
import math
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from b2ff_gym import _libero, inject, snapshot
from b2ff_gym.failures import FAILURE_BINS, FAILURE_TYPES, OBJECT_TYPES, FailureSpec, in_bin, parse_failure
from b2ff_gym.suites import (
    NUM_SETTLE_STEPS,
    SETTLE_ACTION,
    get_suite,
    num_tasks,
    suite_max_counts,
    task_meta,
    unpad_object_state,
)

OBS_MODES = ("rgb+state", "state", "rgb")
RESET_KEYS = ("task_id", "init_state_id", "placement_seed", "failure", "instance")
STATE_DIM = 16  # eef pos (3), eef quat xyzw (4), gripper qpos (2), joint pos (7)
POSE_DIM = 7  # object pos (3) + quat xyzw (4)

INJECT_SETTLE_STEPS = 10  # control steps (0.5 s) the scene settles after an object perturbation
PUSH_MAX_STEPS = 60  # control steps of the closed-loop OSC push (gripper_xy)
PUSH_TOL = 0.001  # m
MAX_ATTEMPTS = 12  # directions tried before a requested failure is declared impossible here
OTHER_OBJECT_TOL = 0.01  # m: a perturbation that moves another object further is rejected
MIN_SETTLED_TILT_DEG = 20.0  # a laydown whose object rolls back below this is no laydown: rejected
# m: lifts tried, lowest first, to clear contacts (App. E: "a small lift when needed"). A plate
# standing on its rim needs ~its radius; a bowl shifted off the ramekin it sits on needs a few cm.
LIFT_STEPS = np.arange(0.0, 0.1201, 0.005)


class B2FFLiberoEnv(gym.Env):
    """One LIBERO suite as a Gymnasium env; ``inject=True`` adds one failure per episode.

    Args:
        suite: ``Object``, ``Spatial``, ``Goal`` or ``Long`` (= ``libero_10``), or the LIBERO name.
        inject: inject one failure per episode (the ``-Inject-`` ids).
        task_id: fix the task for the env's lifetime (exact ``object_state`` size, no padding).
        obs_mode: ``"rgb+state"``, ``"state"`` (no renderer is created: the fast path) or ``"rgb"``.
        action_chunk: ``None`` -> actions (7,); ``L`` -> actions (L, 7) run as L sim steps per ``step``.
        decision_chunk: chunk length used for ``info["recovery_entry"]`` when ``action_chunk`` is None.
        horizon: policy sim steps before truncation (after the settle steps); default: the suite's
            ``max_episode_steps`` (openpi convention).
        camera_height, camera_width, agentview_camera, wrist_camera: rendering.
        render_mode: ``"rgb_array"`` returns the upright agentview frame (works with RecordVideo).
        failure_types, failure_bins, failure_step_range: restrict what is *sampled*.
        fast_step: run LIBERO's control step through :mod:`b2ff_gym.fast_step` (bitwise the same
            trajectories, observations and snapshots, faster); ``False`` runs LIBERO's own step.
            Default: on, unless the environment variable ``B2FF_FAST_STEP=0``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(
        self,
        suite: str = "Goal",
        *,
        inject: bool = False,
        task_id: int | None = None,
        obs_mode: str = "rgb+state",
        action_chunk: int | None = None,
        decision_chunk: int = 10,
        horizon: int | None = None,
        camera_height: int = 128,
        camera_width: int = 128,
        agentview_camera: str = "agentview",
        wrist_camera: str = "robot0_eye_in_hand",
        render_mode: str | None = None,
        failure_types: tuple[str, ...] | list[str] | None = None,
        failure_bins: dict[str, tuple[int, ...]] | None = None,
        failure_step_range: tuple[int, int] | None = None,
        fast_step: bool | None = None,
    ) -> None:
        self.suite = get_suite(suite)
        if obs_mode not in OBS_MODES:
            raise ValueError(f"obs_mode {obs_mode!r} is not one of {', '.join(OBS_MODES)}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode {render_mode!r} is not one of None, 'rgb_array'")
        if action_chunk is not None and (not isinstance(action_chunk, int) or action_chunk < 1):
            raise ValueError(f"action_chunk {action_chunk!r} must be None or a positive int")
        if task_id is not None:
            task_meta(self.suite.name, task_id)  # validates
        self.inject = inject
        self.fixed_task_id = task_id
        self.obs_mode = obs_mode
        self.action_chunk = action_chunk
        self.decision_chunk = action_chunk or decision_chunk
        self.horizon = int(horizon or self.suite.max_episode_steps)
        self.render_mode = render_mode
        self.camera_size = (int(camera_height), int(camera_width))
        self.cameras = {"agentview_image": agentview_camera, "wrist_image": wrist_camera}
        self.failure_types = tuple(failure_types or FAILURE_TYPES)
        for t in self.failure_types:
            if t not in FAILURE_TYPES:
                raise ValueError(f"failure type {t!r} is not one of {', '.join(FAILURE_TYPES)}")
        self.failure_bins = failure_bins
        self.failure_step_range = tuple(failure_step_range or self.suite.failure_step_range)
        self._needs_renderer = obs_mode != "state" or render_mode is not None
        self.fast_step = _libero.fast_step_default() if fast_step is None else bool(fast_step)

        # Observation layout: object slots then articulation joints, padded to the suite maximum
        # unless the task is fixed (see README "Observations").
        if task_id is None:
            self.n_object_slots, self.n_joint_slots = suite_max_counts(self.suite.name)
        else:
            m = task_meta(self.suite.name, task_id)
            self.n_object_slots, self.n_joint_slots = len(m["objects"]), len(m["articulation_joints"])
        obs_spaces: dict[str, spaces.Space] = {}
        if obs_mode != "state":
            for key in self.cameras:
                obs_spaces[key] = spaces.Box(0, 255, (*self.camera_size, 3), np.uint8)
        if obs_mode != "rgb":
            obs_spaces["state"] = spaces.Box(-np.inf, np.inf, (STATE_DIM,), np.float32)
            dim = self.n_object_slots * POSE_DIM + self.n_joint_slots
            obs_spaces["object_state"] = spaces.Box(-np.inf, np.inf, (dim,), np.float32)
        self.observation_space = spaces.Dict(obs_spaces)
        shape = (7,) if action_chunk is None else (action_chunk, 7)
        self.action_space = spaces.Box(-1.0, 1.0, shape, np.float32)

        self._raw: Any = None
        self._task_id: int | None = None
        self._base_snap: snapshot.SimSnapshot | None = None
        self._episode: dict[str, Any] = {}

    # ------------------------------------------------------------------ task / model
    def _load_task(self, task_id: int) -> None:
        if self._task_id == task_id and self._raw is not None:
            return
        if self._raw is not None:
            self._raw.close()
        info = _libero.task_info(self.suite.libero_name, task_id)
        h, w = self.camera_size
        self._raw = _libero.make_raw_env(
            info["bddl_file"], render=self._needs_renderer, camera_height=h, camera_width=w, fast_step=self.fast_step
        )
        self._raw.seed(0)
        self._raw.reset()  # the one slow (model-building) reset per task
        self._base_snap = snapshot.capture(self._raw)
        self._task_id = task_id
        self._meta = task_meta(self.suite.name, task_id)
        self._instruction = info["instruction"]
        e = self._raw.env
        model = e.sim.model._model
        self._fixture_xml = _libero.fixture_xml_poses(e)
        self._obj_bodies = {n: inject.subtree_bodies(model, e.obj_body_id[n]) for n in self._meta["objects"]}
        self._obj_qpos_addr = {
            n: e.sim.model.get_joint_qpos_addr(e.objects_dict[n].joints[-1]) for n in self._meta["objects"]
        }
        self._obj_qvel_addr = {
            n: e.sim.model.get_joint_qvel_addr(e.objects_dict[n].joints[-1]) for n in self._meta["objects"]
        }
        self._joint_qpos_addr = [e.sim.model.get_joint_qpos_addr(j) for j in self._meta["articulation_joints"]]
        # Slot masks depend only on the task: computed once here, copied into each info.
        self._object_mask = np.arange(self.n_object_slots) < len(self._meta["objects"])
        self._articulation_mask = np.arange(self.n_joint_slots) < len(self._meta["articulation_joints"])

    def _sampled_init_state(self, seed: int) -> np.ndarray:
        """A fresh init state from LIBERO's own placement samplers (how its 50 init states were made),
        seeded: objects placed in their BDDL regions, the robot at its reset pose. Training data drawn
        this way keeps the 50 standard init states held out for evaluation."""
        e = self._raw.env
        snapshot.restore(self._raw, self._base_snap)
        # LIBERO's site-conditioned samplers ("on the stove", "in the top drawer") add a fixture's
        # sampled position to its site's world position: right only while the fixture still sits at
        # its XML pose, as in a freshly built model. Put the fixtures there first.
        model = e.sim.model._model
        for bid, pos, quat in self._fixture_xml:
            model.body_pos[bid], model.body_quat[bid] = pos, quat
        state = np.random.get_state()  # LIBERO's samplers draw from numpy's global generator
        np.random.seed(seed)
        try:
            e._reset_internal()
        finally:
            np.random.set_state(state)
        e.sim.forward()
        ids = [bid for bid, _, _ in self._fixture_xml]
        self._sampled_fixtures = (ids, model.body_pos[ids].copy(), model.body_quat[ids].copy())
        return e.sim.get_state().flatten()

    @property
    def raw_env(self) -> Any:
        """The underlying LIBERO ``ControlEnv`` (privileged access for experts and tests)."""
        return self._raw

    @property
    def object_names(self) -> list[str]:
        """Movable objects of the current task, in ``object_state`` slot order."""
        return list(self._meta["objects"]) if self._raw is not None else []

    # ------------------------------------------------------------------ observations
    def _render_camera(self, cam: str) -> np.ndarray:
        h, w = self.camera_size
        # MuJoCo's offscreen buffer is bottom-up: flip to an upright image.
        return np.ascontiguousarray(self._raw.env.sim.render(w, h, camera_name=cam)[::-1])

    def _build_obs(self, raw_obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        obs: dict[str, np.ndarray] = {}
        if self.obs_mode != "state":
            for key, cam in self.cameras.items():
                obs[key] = self._render_camera(cam)
        if self.obs_mode != "rgb":
            obs["state"] = np.concatenate(
                [
                    raw_obs["robot0_eef_pos"],
                    raw_obs["robot0_eef_quat"],
                    raw_obs["robot0_gripper_qpos"],
                    raw_obs["robot0_joint_pos"],
                ]
            ).astype(np.float32)
            obj = np.zeros(self.observation_space["object_state"].shape, np.float32)
            for i, n in enumerate(self._meta["objects"]):
                obj[i * POSE_DIM : i * POSE_DIM + 3] = raw_obs[f"{n}_pos"]
                obj[i * POSE_DIM + 3 : (i + 1) * POSE_DIM] = raw_obs[f"{n}_quat"]
            qpos = self._raw.env.sim.data.qpos
            base = self.n_object_slots * POSE_DIM
            for j, addr in enumerate(self._joint_qpos_addr):
                obj[base + j] = qpos[addr]
            obs["object_state"] = obj
        return obs

    def _info(self, sim_steps: int = 0) -> dict[str, Any]:
        ep = self._episode
        info: dict[str, Any] = {
            "instruction": self._instruction,
            "task_id": self._task_id,
            "init_state_id": ep["init_state_id"],
            "placement_seed": ep["placement_seed"],
            "is_success": ep["success"],
            "sim_steps": sim_steps,
            "episode_sim_steps": ep["t"],
            "object_names": self.object_names,
            "object_mask": self._object_mask.copy(),
            "articulation_mask": self._articulation_mask.copy(),
        }
        if self.inject:
            info["failure"] = copy.deepcopy(ep["failure_info"])
            info["recovery_entry"] = ep["recovery_entry"]
        return info

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = sorted(set(options) - set(RESET_KEYS))
        if unknown:
            raise ValueError(f"unknown reset option(s) {unknown}; allowed: {', '.join(RESET_KEYS)}")
        if "instance" in options:
            inst = options.pop("instance")
            clash = sorted(set(options) & {"task_id", "init_state_id", "placement_seed", "failure"})
            if clash:
                raise ValueError(f"reset options {clash} cannot be combined with 'instance'")
            options.update(self._instance_options(inst))

        rng = self.np_random
        u_task, u_init = rng.random(2)  # always drawn: same seed => same episode
        task_id = options.get("task_id")
        if task_id is None:
            task_id = self.fixed_task_id if self.fixed_task_id is not None else int(u_task * num_tasks(self.suite.name))
        else:
            task_meta(self.suite.name, task_id)
            if self.fixed_task_id is not None and task_id != self.fixed_task_id:
                raise ValueError(f"task_id {task_id} differs from the env's fixed task_id {self.fixed_task_id}")
        n_init = task_meta(self.suite.name, task_id)["n_init_states"]
        init_id = options.get("init_state_id")
        placement_seed = options.get("placement_seed")
        if placement_seed is not None:
            if init_id is not None:
                raise ValueError("reset options init_state_id and placement_seed exclude each other")
            bad = isinstance(placement_seed, bool) or not isinstance(placement_seed, (int, np.integer))
            if bad or placement_seed < 0:
                raise ValueError(f"placement_seed {placement_seed!r} must be an int >= 0")
        elif init_id is None:
            init_id = int(u_init * n_init)
        elif isinstance(init_id, bool) or not isinstance(init_id, (int, np.integer)) or not 0 <= init_id < n_init:
            raise ValueError(f"init_state_id {init_id!r} is not one of 0..{n_init - 1}")

        spec: FailureSpec | None = None
        if "failure" in options and not self.inject and options["failure"] is not None:
            raise ValueError(
                f"{self.spec.id if self.spec else 'this env'} does not inject failures; use the -Inject- id"
            )
        if self.inject:
            fopt = options.get("failure", {})
            if fopt is not None:
                types = self.failure_types
                if (
                    isinstance(fopt, dict)
                    and fopt.get("object") is None
                    and not _goal_objects(task_meta(self.suite.name, task_id))
                ):
                    # No movable goal object (e.g. "turn on the stove"): sample only gripper pushes.
                    types = tuple(t for t in types if t not in OBJECT_TYPES)
                    if not types and fopt.get("type") is None:
                        raise ValueError(
                            f"task {task_id} has no movable goal object and failure_types {self.failure_types} "
                            "allows only object failures"
                        )
                spec = parse_failure(
                    fopt,
                    rng,
                    step_range=self.failure_step_range,
                    max_step=self.horizon,
                    types=types or self.failure_types,
                    bins=self.failure_bins,
                )
                if spec.type in OBJECT_TYPES:
                    self._check_object_choice(task_id, spec.object)

        self._load_task(int(task_id))
        if placement_seed is not None:
            init_state = self._sampled_init_state(int(placement_seed))
        else:
            init_state = _libero.init_states(self.suite.libero_name, task_id)[init_id]
        snapshot.restore(self._raw, self._base_snap)  # also the fixtures' standard placement
        if placement_seed is not None:  # this episode's sampled fixture placement
            ids, pos, quat = self._sampled_fixtures
            model = self._raw.env.sim.model._model
            model.body_pos[ids], model.body_quat[ids] = pos, quat
        self._raw.set_init_state(init_state)
        self._episode = {
            "init_state_id": None if init_id is None else int(init_id),
            "placement_seed": None if placement_seed is None else int(placement_seed),
            "t": 0,
            "success": False,
            "done": False,
            "gripper_cmd": SETTLE_ACTION[-1],
            "failure_spec": spec,
            "failure_info": None
            if spec is None
            else {
                "injected": False,
                "type": spec.type,
                "bin": spec.bin,
                "step": spec.step,
                "requested": spec.to_dict(),
            },
            "recovery_entry": None,
        }
        raw_obs = None
        for _ in range(NUM_SETTLE_STEPS):  # not counted in the horizon (openpi num_steps_wait)
            raw_obs, _, _, _ = self._raw.step(np.asarray(SETTLE_ACTION))
        self._raw_obs = raw_obs
        return self._build_obs(raw_obs), self._info()

    def _check_object_choice(self, task_id: int, obj: str | None) -> None:
        meta = task_meta(self.suite.name, task_id)
        if obj is not None and obj not in meta["objects"]:
            raise ValueError(f"failure object {obj!r} is not one of the task's objects {meta['objects']}")
        if obj is None and not _goal_objects(meta):
            raise ValueError(
                f"task {task_id} ({meta['instruction']!r}) has no movable goal object for object failures; "
                f"name one of {meta['objects']} or use gripper_xy"
            )

    def _instance_options(self, inst: Any) -> dict[str, Any]:
        if not isinstance(inst, dict) or not {"suite", "task_id", "init_state_id", "failure"} <= set(inst):
            raise ValueError("instance must be a dict with suite, task_id, init_state_id, failure (see load_instances)")
        if get_suite(inst["suite"]).name != self.suite.name:
            raise ValueError(f"instance suite {inst['suite']!r} does not match the env's suite {self.suite.name!r}")
        return {"task_id": inst["task_id"], "init_state_id": inst["init_state_id"], "failure": inst["failure"]}

    def _check_action(self, action: Any) -> np.ndarray:
        a = np.asarray(action, dtype=np.float64)
        if a.shape != self.action_space.shape:
            raise ValueError(f"action shape {a.shape} is not the action space's {self.action_space.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError("action contains NaN or inf")
        return np.clip(a, -1.0, 1.0).reshape(-1, 7)  # LIBERO clips to [-1, 1] too

    def step(self, action: Any):
        if not self._episode:
            raise RuntimeError("call reset() before step()")
        actions = self._check_action(action)
        ep = self._episode
        if ep["done"]:
            raise RuntimeError("episode is over (terminated or truncated): call reset()")
        ran = 0
        for a in actions:
            raw_obs, _, success, _ = self._raw.step(a)
            self._raw_obs = raw_obs
            ep["gripper_cmd"] = float(a[-1])
            ep["t"] += 1
            ran += 1
            if success:
                ep["success"] = True
                break
            spec = ep["failure_spec"]
            if spec is not None and ep["t"] == spec.step and not ep["failure_info"]["injected"]:
                self._inject(spec)
                if ep["success"]:
                    break
            if ep["t"] >= self.horizon:
                break
        terminated = ep["success"]
        truncated = not terminated and ep["t"] >= self.horizon
        ep["done"] = terminated or truncated
        obs = self._build_obs(self._raw_obs)
        return obs, float(terminated), terminated, truncated, self._info(ran)

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        return self._render_camera(self.cameras["agentview_image"])

    def render_state(
        self, state: Any, object_state: Any, *, solve_ik: bool = True, ik_iters: int = 200
    ) -> dict[str, np.ndarray]:
        """Images of the current task with the robot and objects posed as in ``state`` / ``object_state``
        (the layouts of ``obs["state"]`` / ``obs["object_state"]``, exact or suite-padded), e.g. a
        predicted milestone (issue 4: the bank filmstrip). Nothing is simulated: poses are written into
        the sim, the cameras render, and the sim is put back exactly.

        ``state[9:16]`` (arm joints) seeds the arm; with ``solve_ik`` damped least squares then moves it
        to the eef pose ``state[0:7]`` (a predicted state's joints need not match its eef pose).
        Needs a renderer: make the env with ``obs_mode="rgb"``/``"rgb+state"`` or ``render_mode="rgb_array"``.
        """
        if not self._needs_renderer:
            raise RuntimeError(
                "render_state needs a renderer: make the env with obs_mode='rgb+state' (or render_mode='rgb_array')"
            )
        if self._raw is None or not self._episode:
            raise RuntimeError("call reset() before render_state()")
        state = np.asarray(state, np.float64).reshape(-1)
        obj = np.asarray(object_state, np.float64).reshape(-1)
        n_obj, n_j = len(self._meta["objects"]), len(self._meta["articulation_joints"])
        if state.shape != (16,):
            raise ValueError(
                f"state must have 16 values (eef pos, eef quat xyzw, gripper 2, arm joints 7), not {state.shape}"
            )
        obj = unpad_object_state(obj, n_obj, n_j, self.n_object_slots, self.n_joint_slots)
        e = self._raw.env
        model, data = e.sim.model._model, e.sim.data._data
        robot = e.robots[0]
        snap = snapshot.capture(self._raw)
        try:
            for i, n in enumerate(self._meta["objects"]):
                a = self._obj_qpos_addr[n][0]
                pos, q = obj[i * POSE_DIM : i * POSE_DIM + 3], obj[i * POSE_DIM + 3 : (i + 1) * POSE_DIM]
                data.qpos[a : a + 3] = pos
                data.qpos[a + 3 : a + 7] = np.array([q[3], q[0], q[1], q[2]]) / max(np.linalg.norm(q), 1e-9)
            for j, addr in enumerate(self._joint_qpos_addr):
                data.qpos[addr] = obj[n_obj * POSE_DIM + j]
            data.qpos[robot._ref_gripper_joint_pos_indexes] = state[7:9]
            arm = np.asarray(robot._ref_joint_pos_indexes)
            data.qpos[arm] = state[9:16]
            data.qvel[:] = 0
            mujoco.mj_forward(model, data)
            if solve_ik:
                self._ik(state[0:3], state[3:7], ik_iters)
            return {key: self._render_camera(cam) for key, cam in self.cameras.items()}
        finally:
            snapshot.restore(self._raw, snap)

    def _ik(self, pos: np.ndarray, quat_xyzw: np.ndarray, iters: int) -> None:
        """Damped-least-squares IK of the arm to an eef pose (grip-site position, hand-body rotation,
        as robosuite's ``eef_pos`` / ``eef_quat`` observables define them); leaves the sim posed."""
        e = self._raw.env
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

    def close(self) -> None:
        if self._raw is not None:
            self._raw.close()
            self._raw = None
            self._task_id = None

    # ------------------------------------------------------------------ snapshot / restore
    def snapshot(self) -> snapshot.SimSnapshot:
        """Picklable exact state; ``restore`` then the same actions give bitwise-identical futures."""
        if not self._episode:
            raise RuntimeError("call reset() before snapshot()")
        snap = snapshot.capture(self._raw)
        extra = {
            "suite": self.suite.name,
            "task_id": self._task_id,
            "episode": copy.deepcopy(self._episode),
            "np_random": copy.deepcopy(self.np_random.bit_generator.state),
            "raw_obs": copy.deepcopy(self._raw_obs),
        }
        return snapshot.SimSnapshot(**{**snap.__dict__, "extra": extra})

    def restore(self, snap: snapshot.SimSnapshot) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Restore a snapshot of this suite (switching task if needed); returns (obs, info)."""
        extra = snap.extra
        if extra.get("suite") != self.suite.name:
            raise ValueError(f"snapshot of suite {extra.get('suite')!r} cannot be restored in {self.suite.name!r}")
        if self.fixed_task_id is not None and extra["task_id"] != self.fixed_task_id:
            raise ValueError(f"snapshot task {extra['task_id']} differs from the env's fixed task {self.fixed_task_id}")
        self._load_task(extra["task_id"])
        snapshot.restore(self._raw, snap)
        self._episode = copy.deepcopy(extra["episode"])
        self.np_random.bit_generator.state = copy.deepcopy(extra["np_random"])
        # The observation returned at snapshot time: recomputing it would advance the observables'
        # sampling timers and shift every later sample.
        self._raw_obs = copy.deepcopy(extra["raw_obs"])
        return self._build_obs(self._raw_obs), self._info()

    # ------------------------------------------------------------------ failure injection
    def _injection_step(self, pos_cmd: np.ndarray | None = None) -> None:
        """One control step the policy does not see: hold the pose (or move by ``pos_cmd``), keep the
        last gripper command."""
        a = np.zeros(7)
        if pos_cmd is not None:
            a[:3] = pos_cmd
        a[-1] = self._episode["gripper_cmd"]
        self._raw_obs, _, success, _ = self._raw.step(a)
        self._episode["success"] = self._episode["success"] or bool(success)

    def _object_xy(self) -> dict[str, np.ndarray]:
        data = self._raw.env.sim.data
        return {n: data.qpos[a[0] : a[0] + 3].copy() for n, a in self._obj_qpos_addr.items()}

    def _resolve_object(self, spec: FailureSpec) -> str:
        if spec.object is not None:
            return spec.object
        # Paper App. E: the target or goal object; for a multi-step goal, one not yet in its goal state.
        goals = _goal_objects(self._meta)
        for pred, name in goals:
            if not self._raw.env._eval_predicate(pred):
                return name
        return goals[0][1]

    def _inject(self, spec: FailureSpec) -> None:
        """Apply ``spec`` at the end of policy sim step ``spec.step``, retrying other directions."""
        ep = self._episode
        rng = self.np_random
        before = self.snapshot()
        attempts: list[dict[str, Any]] = []
        obj = None if spec.type == "gripper_xy" else self._resolve_object(spec)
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
            result, reason = self._apply(spec.type, spec.bin, params, obj)
            if result is not None:
                break
            attempts.append(
                {k2: params[k2] for k2 in ("direction_deg", "axis", "sign") if k2 in params} | {"rejected": reason}
            )
            self._restore_keep_rng(before)
        info = ep["failure_info"]
        info.update({"object": obj, "attempts": attempts, "sim_step": ep["t"]})
        if result is None:
            info["injected"] = False
            info["error"] = f"no valid {spec.type} perturbation in bin {spec.bin} after {MAX_ATTEMPTS} directions"
            return
        info.update({"injected": True, "applied": result, "used": {k2: params[k2] for k2 in params if k2 != "step"}})
        # Paper App. B.1: a perturbation between two decision chunks starts recovery at the next one.
        ep["recovery_entry"] = math.ceil(ep["t"] / self.decision_chunk)

    def _restore_keep_rng(self, snap: snapshot.SimSnapshot) -> None:
        """Undo a rejected attempt: sim, observation and success flag; the RNG stream goes on."""
        snapshot.restore(self._raw, snap)
        self._raw_obs = copy.deepcopy(snap.extra["raw_obs"])
        self._episode["success"] = snap.extra["episode"]["success"]

    def _apply(self, ftype: str, fbin: int, p: dict[str, Any], obj: str | None) -> tuple[dict[str, Any] | None, str]:
        e = self._raw.env
        model, data = e.sim.model._model, e.sim.data._data
        objs_before = self._object_xy()
        if ftype == "gripper_xy":
            eef0 = data.site_xpos[e.robots[0].eef_site_id].copy()
            th = np.deg2rad(p["direction_deg"])
            target = eef0 + p["magnitude_m"] * np.array([np.cos(th), np.sin(th), 0.0])
            why = inject.workspace_violation(self._raw, target)
            if why:
                return None, why
            # Closed-loop OSC push: the policy is not queried while it is applied (see README).
            for _ in range(PUSH_MAX_STEPS):
                err = target - data.site_xpos[e.robots[0].eef_site_id]
                if np.linalg.norm(err[:2]) < PUSH_TOL:
                    break
                self._injection_step(np.clip(1.5 * err / 0.05, -1.0, 1.0))
            for _ in range(3):
                self._injection_step()
            eef1 = data.site_xpos[e.robots[0].eef_site_id].copy()
            disp = eef1[:2] - eef0[:2]
            applied = {
                "magnitude_m": float(np.linalg.norm(disp)),
                "direction_deg": float(np.degrees(np.arctan2(disp[1], disp[0])) % 360),
                "dz_m": float(eef1[2] - eef0[2]),
            }
            if not in_bin(ftype, fbin, applied["magnitude_m"]):
                return None, f"push reached {applied['magnitude_m']:.4f} m, outside bin {FAILURE_BINS[ftype][fbin]}"
            objs_after = self._object_xy()
            for n in objs_before:
                moved = np.linalg.norm(objs_after[n][:2] - objs_before[n][:2])
                carried = np.linalg.norm((objs_after[n][:2] - objs_before[n][:2]) - disp) < 0.015
                if moved > OTHER_OBJECT_TOL and not carried:
                    return None, f"push moved {n} by {moved:.3f} m"
            return applied, ""

        qa, va = self._obj_qpos_addr[obj], self._obj_qvel_addr[obj]
        pose0 = data.qpos[qa[0] : qa[1]].copy()  # pos (3) + quat wxyz (4)
        new = pose0.copy()
        if ftype == "object_xy":
            th = np.deg2rad(p["direction_deg"])
            new[:2] += p["magnitude_m"] * np.array([np.cos(th), np.sin(th)])
        else:
            new[3:] = inject.tilted_quat(pose0[3:], p["axis"], p["sign"], p["angle_deg"])
        why = inject.workspace_violation(self._raw, new[:3], reference=pose0[:3])
        if why:
            return None, why
        lift_used = None
        for lift in LIFT_STEPS:
            data.qpos[qa[0] : qa[1]] = new + np.array([0, 0, lift, 0, 0, 0, 0])
            data.qvel[va[0] : va[1]] = 0.0
            mujoco.mj_forward(model, data)
            depth, other = inject.max_penetration(model, data, self._obj_bodies[obj])
            if depth <= inject.PENETRATION_TOL:
                lift_used = lift
                break
        if lift_used is None:
            return None, f"interpenetrates {other} by {depth * 1000:.1f} mm"
        placed = data.qpos[qa[0] : qa[1]].copy()
        for _ in range(INJECT_SETTLE_STEPS):
            self._injection_step()
        pose1 = data.qpos[qa[0] : qa[1]].copy()
        disp = pose1[:2] - pose0[:2]
        applied = {
            "magnitude_m": float(np.linalg.norm(disp)),  # after settling
            "direction_deg": float(np.degrees(np.arctan2(disp[1], disp[0])) % 360),
            # Laydown: the tilt written into the free joint, measured from the sim pose, and where
            # the dynamics left it (round-based objects such as bowls roll partly back).
            "tilt_deg": inject.tilt_deg(pose0[3:], placed[3:]),
            "settled_tilt_deg": inject.tilt_deg(pose0[3:], pose1[3:]),
            "lift_m": float(lift_used),
            "dz_m": float(pose1[2] - pose0[2]),
        }
        value = applied["magnitude_m"] if ftype == "object_xy" else applied["tilt_deg"]
        if not in_bin(ftype, fbin, value):
            return None, f"applied {value:.4g}, outside bin {FAILURE_BINS[ftype][fbin]}"
        if ftype == "object_laydown" and applied["settled_tilt_deg"] < MIN_SETTLED_TILT_DEG:
            return None, f"object rolled back upright (settled tilt {applied['settled_tilt_deg']:.1f} deg)"
        why = inject.workspace_violation(self._raw, pose1[:3], reference=pose0[:3])
        if why:
            return None, f"after settling: {why}"
        objs_after = self._object_xy()
        for n in objs_before:
            if n != obj and np.linalg.norm(objs_after[n][:2] - objs_before[n][:2]) > OTHER_OBJECT_TOL:
                return None, f"moved {n} too"
        return applied, ""


def _goal_objects(meta: dict[str, Any]) -> list[tuple[list[str], str]]:
    """(predicate, object) for each goal predicate whose first argument is a movable object."""
    return [(pred, pred[1]) for pred in meta["goal_state"] if len(pred) == 3 and pred[1] in meta["objects"]]
