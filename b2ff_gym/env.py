"""``B2FFLiberoEnv``: real LIBERO tasks as a Gymnasium env, with one optional injected failure.

Paper Sec. 4.1 and App. E ("Failure-Injected LIBERO Benchmark"), App. B.1 (recovery entry).
"""

from __future__ import annotations

import copy
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from b2ff_gym import _libero, inject, render, snapshot
from b2ff_gym.failures import FAILURE_TYPES
from b2ff_gym.options import parse_reset_options
from b2ff_gym.physics import PHYSICS
from b2ff_gym.suites import (
    NUM_SETTLE_STEPS,
    POSE_DIM,
    SETTLE_ACTION,
    get_suite,
    suite_max_counts,
    task_meta,
)

OBS_MODES = ("rgb+state", "state", "rgb")
# what B2FFLiberoEnv holds per built task (kept together for ``task_cache``)
_TASK_FIELDS = (
    "_raw",
    "_base_snap",
    "_task_id",
    "_meta",
    "_instruction",
    "_fixture_xml",
    "_obj_bodies",
    "_obj_qpos_addr",
    "_obj_qvel_addr",
    "_joint_qpos_addr",
    "_object_mask",
    "_articulation_mask",
)
STATE_DIM = 16  # eef pos (3), eef quat xyzw (4), gripper qpos (2), joint pos (7)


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
        physics: ``"exact"`` (bitwise LIBERO's physics) or ``"split"`` (one forward per substep:
            MuJoCo's ``mj_step1`` -> controller -> ``mj_step2``; the same physics and control law, not the
            same bits, ~2x faster; README "Physics"). Snapshots carry the mode, and a snapshot of the
            other mode is refused on restore; :meth:`set_physics` switches a running episode.
        task_cache: built task models kept (least recently used first out): switching back to a kept
            task costs a reset instead of a model build (2-5 s), at 0.2-0.4 GB per model. 1: only the
            current one (a switch closes it).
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
        physics: str = "exact",
        task_cache: int = 1,
    ) -> None:
        self.suite = get_suite(suite)
        if not isinstance(task_cache, int) or task_cache < 1:
            raise ValueError(f"task_cache {task_cache!r} must be a positive int")
        self.task_cache = task_cache
        if physics not in PHYSICS:
            raise ValueError(f"physics {physics!r} is not one of {', '.join(PHYSICS)}")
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
        if physics == "split" and not self.fast_step:
            raise ValueError("physics='split' runs on the fast step: drop fast_step=False (or B2FF_FAST_STEP=0)")
        self.physics = physics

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
        self._built: dict[int, dict[str, Any]] = {}  # task -> its _TASK_FIELDS, least recently used first

    # ------------------------------------------------------------------ task / model
    def _load_task(self, task_id: int) -> None:
        if self._task_id == task_id and self._raw is not None:
            return
        kept = self._built.pop(task_id, None)
        if self._raw is not None:  # kept for a switch back, or closed
            self._built[self._task_id] = {f: getattr(self, f) for f in _TASK_FIELDS}
            while len(self._built) > self.task_cache - 1:
                self._built.pop(next(iter(self._built)))["_raw"].close()
        if kept is not None:  # every episode starts from the base snapshot: as good as a fresh build
            for f, v in kept.items():
                setattr(self, f, v)
            if self.fast_step:
                self._raw.env._b2ff_fast_step.set_physics(self.physics)
            return
        info = _libero.task_info(self.suite.libero_name, task_id)
        h, w = self.camera_size
        self._raw = _libero.make_raw_env(
            info["bddl_file"],
            render=self._needs_renderer,
            camera_height=h,
            camera_width=w,
            fast_step=self.fast_step,
            physics=self.physics,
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

    def set_physics(self, physics: str) -> None:
        """Switch the physics mode (``exact`` / ``split``) from the next step on, mid-episode too (the
        validation of ``split`` branches it from ``exact`` recovery entries). Snapshots taken after it
        carry the new mode."""
        if physics not in PHYSICS:
            raise ValueError(f"physics {physics!r} is not one of {', '.join(PHYSICS)}")
        if physics == "split" and not self.fast_step:
            raise ValueError("physics='split' runs on the fast step: this env was made with fast_step=False")
        if self._raw is not None and self.fast_step:
            self._raw.env._b2ff_fast_step.set_physics(physics)  # raises where the integrator cannot split
        self.physics = physics

    @property
    def raw_env(self) -> Any:
        """The underlying LIBERO ``ControlEnv`` (privileged access for experts and tests)."""
        return self._raw

    @property
    def object_names(self) -> list[str]:
        """Movable objects of the current task, in ``object_state`` slot order."""
        return list(self._meta["objects"]) if self._raw is not None else []

    # ------------------------------------------------------------------ observations
    def _build_obs(self, raw_obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        obs: dict[str, np.ndarray] = {}
        if self.obs_mode != "state":
            for key, cam in self.cameras.items():
                obs[key] = render.render_camera(self, cam)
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
            "physics": self.physics,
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
        task_id, init_id, placement_seed, spec = parse_reset_options(self, options)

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
                inject.inject_failure(self, spec)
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
        return render.render_camera(self, self.cameras["agentview_image"])

    def render_state(
        self, state: Any, object_state: Any, *, solve_ik: bool = True, ik_iters: int = 200
    ) -> dict[str, np.ndarray]:
        """Images of the scene posed as in ``state`` / ``object_state`` (``b2ff_gym.render.render_state``)."""
        return render.render_state(self, state, object_state, solve_ik=solve_ik, ik_iters=ik_iters)

    def close(self) -> None:
        for kept in self._built.values():
            kept["_raw"].close()
        self._built.clear()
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
            "physics": self.physics,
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
        physics = extra.get("physics", "exact")  # snapshots from before the option were exact
        if physics != self.physics:
            raise ValueError(
                f"snapshot taken under physics={physics!r} cannot be restored under physics={self.physics!r}: "
                f"its future would mix modes (make the env with physics={physics!r}, or call set_physics first)"
            )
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
