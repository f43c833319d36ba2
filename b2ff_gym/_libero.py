"""The only module that touches LIBERO / robosuite construction directly.

Imports are lazy so that ``import b2ff_gym`` (registration, instance files) stays fast.
"""

from __future__ import annotations

import contextlib
import functools
import io
import os
import xml.etree.ElementTree as ET
from typing import Any

import numpy as np

# Headless rendering: EGL unless the user chose another backend (must precede the mujoco import).
os.environ.setdefault("MUJOCO_GL", "egl")
if os.environ["MUJOCO_GL"] == "egl":
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")


# Episode length is enforced by B2FFLiberoEnv in sim steps; robosuite's own horizon is set out of reach.
_RAW_HORIZON = 1_000_000


@functools.cache
def _benchmark(libero_name: str) -> Any:
    with contextlib.redirect_stdout(io.StringIO()):  # LIBERO prints its task-order banner
        from libero.libero import benchmark

        return benchmark.get_benchmark_dict()[libero_name]()


def task_info(libero_name: str, task_id: int) -> dict[str, Any]:
    """Name, instruction, BDDL path and number of init states of one LIBERO task."""
    from libero.libero import get_libero_path

    bench = _benchmark(libero_name)
    task = bench.get_task(task_id)
    return {
        "name": task.name,
        "instruction": task.language,
        "bddl_file": os.path.join(get_libero_path("bddl_files"), task.problem_folder, task.bddl_file),
        "n_init_states": len(bench.get_task_init_states(task_id)),
    }


@functools.lru_cache(maxsize=64)
def init_states(libero_name: str, task_id: int) -> np.ndarray:
    """(N, D) float64 LIBERO init states (flattened MuJoCo [time, qpos, qvel]) of one task."""
    states = np.asarray(_benchmark(libero_name).get_task_init_states(task_id), dtype=np.float64)
    states.setflags(write=False)
    return states


def fast_step_default() -> bool:
    """``B2FF_FAST_STEP=0`` in the environment turns the fast step off wherever the caller does not choose."""
    value = os.environ.get("B2FF_FAST_STEP", "1").strip().lower()
    if value not in ("0", "1", "false", "true", "off", "on"):
        raise ValueError(f"B2FF_FAST_STEP={value!r} is not one of 0, 1 (false/true, off/on)")
    return value in ("1", "true", "on")


def make_raw_env(
    bddl_file: str,
    *,
    render: bool,
    camera_height: int = 128,
    camera_width: int = 128,
    fast_step: bool | None = None,
    physics: str = "exact",
) -> Any:
    """LIBERO's ControlEnv with no camera observables (we render ourselves, only when asked).

    ``render=False`` creates no renderer at all. ``hard_reset=False`` keeps the model between resets
    (2-3 s -> 0.03 s); a new build loads the compiled model from :mod:`b2ff_gym.model_cache` (2.2 s ->
    0.3 s after the first build of the task on this machine). ``fast_step`` installs
    :mod:`b2ff_gym.fast_step` (bitwise LIBERO's step, faster); ``False`` keeps LIBERO's own step;
    ``None``: :func:`fast_step_default`. ``physics``: the fast step's mode (``exact`` / ``split``).
    """
    from libero.libero.envs.env_wrapper import ControlEnv

    from b2ff_gym import model_cache

    model_cache.install()  # the task's compiled model from the disk cache (b2ff_gym.model_cache)
    env = ControlEnv(
        bddl_file_name=bddl_file,
        use_camera_obs=False,
        has_renderer=False,
        has_offscreen_renderer=render,
        camera_heights=camera_height,
        camera_widths=camera_width,
        hard_reset=False,
        horizon=_RAW_HORIZON,
        ignore_done=True,
    )
    if fast_step is None:
        fast_step = fast_step_default()
    if fast_step:
        from b2ff_gym import fast_step as _fast_step

        _fast_step.install(env, physics)
    elif physics != "exact":
        raise ValueError(f"physics={physics!r} runs on the fast step: drop fast_step=False (or B2FF_FAST_STEP=0)")
    return env


def fixture_xml_poses(robosuite_env: Any) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """(body id, pos, quat wxyz) of every fixture's root body as written in the model XML (MuJoCo's
    defaults 0 0 0 / 1 0 0 0 where absent): where a freshly built model has them, before LIBERO's
    reset moves them to their sampled placement."""
    root = ET.fromstring(robosuite_env.model.get_xml())
    out = []
    for obj in robosuite_env.fixtures_dict.values():
        body = root.find(f".//body[@name='{obj.root_body}']")
        quat_s = body.get("quat") if body is not None else None
        pos = np.array([float(v) for v in ((body.get("pos") if body is not None else None) or "0 0 0").split()])
        quat = np.array([float(v) for v in (quat_s or "1 0 0 0").split()])
        out.append((robosuite_env.sim.model.body_name2id(obj.root_body), pos, quat))
    return out
