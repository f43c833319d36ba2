"""The four LIBERO suites b2ff registers, and static per-task metadata.

Task metadata (object names, articulated joints, BDDL goal) lives in ``data/suite_meta.json`` so that
observation spaces can be sized for a whole suite without building ten MuJoCo models (2-5 s each).
``python -m b2ff_gym.suites`` regenerates the file from LIBERO itself; a test checks it against the
live model.
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from b2ff_gym._libero import make_raw_env, task_info

DATA_DIR = Path(__file__).parent / "data"
META_FILE = DATA_DIR / "suite_meta.json"


@dataclass(frozen=True)
class SuiteSpec:
    """One registered suite."""

    name: str  # our name, used in env ids: B2FFLibero-<name>[-Inject]-v0
    libero_name: str  # LIBERO benchmark name
    max_episode_steps: int  # sim steps after the settle steps (openpi's LIBERO example, see README)
    failure_step_range: tuple[int, int]  # inclusive sim-step range for sampled injection times


# max_episode_steps: openpi `examples/libero/main.py` (libero_spatial 220, libero_object 280,
# libero_goal 300, libero_10 520), counted after `num_steps_wait=10` no-op settle steps; the
# convention of most LIBERO VLA papers. failure_step_range: the manipulation phase of a typical
# rollout (approach/grasp/transport), see README "Held-out instances".
SUITES: dict[str, SuiteSpec] = {
    s.name: s
    for s in (
        SuiteSpec("Object", "libero_object", 280, (40, 120)),
        SuiteSpec("Spatial", "libero_spatial", 220, (30, 100)),
        SuiteSpec("Goal", "libero_goal", 300, (30, 110)),
        SuiteSpec("Long", "libero_10", 520, (40, 220)),
    )
}
NUM_SETTLE_STEPS = 10  # openpi's num_steps_wait: objects settle after the init state is loaded
SETTLE_ACTION = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0)  # openpi's LIBERO_DUMMY_ACTION (gripper open)
POSE_DIM = 7  # one object slot of ``object_state``: pos (3) + quat xyzw (4)


def get_suite(name: str) -> SuiteSpec:
    """Suite by our name (``Goal``) or LIBERO name (``libero_goal``), in any case; unknown names raise."""
    for spec in SUITES.values():
        if name.lower() in (spec.name.lower(), spec.libero_name.lower()):
            return spec
    allowed = ", ".join(f"{s.name} ({s.libero_name})" for s in SUITES.values())
    raise ValueError(f"suite {name!r} is not one of {allowed}")


@functools.cache
def _meta() -> dict[str, list[dict[str, Any]]]:
    return json.loads(META_FILE.read_text())


def task_meta(suite: str, task_id: int) -> dict[str, Any]:
    """Static metadata of one task: name, instruction, objects, articulation_joints, goal_state."""
    tasks = _meta()[get_suite(suite).libero_name]
    if not isinstance(task_id, (int,)) or isinstance(task_id, bool) or not 0 <= task_id < len(tasks):
        raise ValueError(f"task_id {task_id!r} is not one of 0..{len(tasks) - 1} for suite {suite!r}")
    return tasks[task_id]


def num_tasks(suite: str) -> int:
    return len(_meta()[get_suite(suite).libero_name])


def suite_max_counts(suite: str) -> tuple[int, int]:
    """(max movable objects, max articulated joints) over the suite's tasks: the padded layout."""
    tasks = _meta()[get_suite(suite).libero_name]
    return max(len(t["objects"]) for t in tasks), max(len(t["articulation_joints"]) for t in tasks)


def unpad_object_state(obj: Any, n_objects: int, n_joints: int, n_slots: int, n_joint_slots: int) -> Any:
    """A task's exact ``object_state`` (7 * n_objects + n_joints,) from either that or the suite-padded
    layout an env made without ``task_id`` returns (n_slots object slots, then n_joint_slots joints,
    empty ones zero). Raises ValueError for any other size."""
    obj = np.asarray(obj)
    exact, padded = 7 * n_objects + n_joints, 7 * n_slots + n_joint_slots
    if obj.shape[-1] == padded != exact:
        return np.concatenate([obj[..., : 7 * n_objects], obj[..., 7 * n_slots : 7 * n_slots + n_joints]], axis=-1)
    if obj.shape[-1] != exact:
        raise ValueError(f"object_state has {obj.shape[-1]} values; this task needs {exact} (or {padded} padded)")
    return obj


def build_meta() -> dict[str, list[dict[str, Any]]]:
    """Read every task's metadata from LIBERO (builds each model once: ~3 s a task)."""
    out: dict[str, list[dict[str, Any]]] = {}
    for spec in SUITES.values():
        tasks = []
        for task_id in range(10):
            info = task_info(spec.libero_name, task_id)
            raw = make_raw_env(info["bddl_file"], render=False)
            raw.reset()
            e = raw.env
            tasks.append(
                {
                    "task_id": task_id,
                    "name": info["name"],
                    "instruction": info["instruction"],
                    "objects": list(e.objects_dict.keys()),
                    "fixtures": list(e.fixtures_dict.keys()),
                    "articulation_joints": [j for fx in e.fixtures_dict.values() for j in fx.joints],
                    "goal_state": e.parsed_problem["goal_state"],
                    "n_init_states": info["n_init_states"],
                }
            )
            raw.close()
        out[spec.libero_name] = tasks
    return out


if __name__ == "__main__":
    META_FILE.write_text(json.dumps(build_meta(), indent=1) + "\n")
    print(f"wrote {META_FILE}")
