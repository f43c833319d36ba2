"""Reset options of ``B2FFLiberoEnv``: which task, init state or placement seed, and failure an episode
uses (paper App. E: an instance fixes all three)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from b2ff_gym.failures import OBJECT_TYPES, FailureSpec, parse_failure
from b2ff_gym.inject import goal_objects
from b2ff_gym.suites import get_suite, num_tasks, task_meta

if TYPE_CHECKING:
    from b2ff_gym.env import B2FFLiberoEnv

RESET_KEYS = ("task_id", "init_state_id", "placement_seed", "failure", "instance")


def parse_reset_options(env: B2FFLiberoEnv, options: dict[str, Any] | None) -> tuple[Any, Any, Any, FailureSpec | None]:
    """Validate ``reset`` options and draw what they leave open: task, init state (or placement seed), failure.

    Draws ``env.np_random`` exactly as ``reset`` always has (same seed => same episode). Returns
    ``(task_id, init_state_id, placement_seed, failure spec)``; exactly one of the middle two is None.
    """
    options = dict(options or {})
    unknown = sorted(set(options) - set(RESET_KEYS))
    if unknown:
        raise ValueError(f"unknown reset option(s) {unknown}; allowed: {', '.join(RESET_KEYS)}")
    if "instance" in options:
        inst = options.pop("instance")
        clash = sorted(set(options) & {"task_id", "init_state_id", "placement_seed", "failure"})
        if clash:
            raise ValueError(f"reset options {clash} cannot be combined with 'instance'")
        options.update(_instance_options(env, inst))

    rng = env.np_random
    u_task, u_init = rng.random(2)  # always drawn: same seed => same episode
    task_id = options.get("task_id")
    if task_id is None:
        task_id = env.fixed_task_id if env.fixed_task_id is not None else int(u_task * num_tasks(env.suite.name))
    else:
        task_meta(env.suite.name, task_id)
        if env.fixed_task_id is not None and task_id != env.fixed_task_id:
            raise ValueError(f"task_id {task_id} differs from the env's fixed task_id {env.fixed_task_id}")
    n_init = task_meta(env.suite.name, task_id)["n_init_states"]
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
    if "failure" in options and not env.inject and options["failure"] is not None:
        raise ValueError(f"{env.spec.id if env.spec else 'this env'} does not inject failures; use the -Inject- id")
    if env.inject:
        fopt = options.get("failure", {})
        if fopt is not None:
            types = env.failure_types
            if (
                isinstance(fopt, dict)
                and fopt.get("object") is None
                and not goal_objects(task_meta(env.suite.name, task_id))
            ):
                # No movable goal object (e.g. "turn on the stove"): sample only gripper pushes.
                types = tuple(t for t in types if t not in OBJECT_TYPES)
                if not types and fopt.get("type") is None:
                    raise ValueError(
                        f"task {task_id} has no movable goal object and failure_types {env.failure_types} "
                        "allows only object failures"
                    )
            spec = parse_failure(
                fopt,
                rng,
                step_range=env.failure_step_range,
                max_step=env.horizon,
                types=types or env.failure_types,
                bins=env.failure_bins,
            )
            if spec.type in OBJECT_TYPES:
                _check_object_choice(env, task_id, spec.object)
    return task_id, init_id, placement_seed, spec


def _check_object_choice(env: B2FFLiberoEnv, task_id: int, obj: str | None) -> None:
    meta = task_meta(env.suite.name, task_id)
    if obj is not None and obj not in meta["objects"]:
        raise ValueError(f"failure object {obj!r} is not one of the task's objects {meta['objects']}")
    if obj is None and not goal_objects(meta):
        raise ValueError(
            f"task {task_id} ({meta['instruction']!r}) has no movable goal object for object failures; "
            f"name one of {meta['objects']} or use gripper_xy"
        )


def _instance_options(env: B2FFLiberoEnv, inst: Any) -> dict[str, Any]:
    if not isinstance(inst, dict) or not {"suite", "task_id", "init_state_id", "failure"} <= set(inst):
        raise ValueError("instance must be a dict with suite, task_id, init_state_id, failure (see load_instances)")
    if get_suite(inst["suite"]).name != env.suite.name:
        raise ValueError(f"instance suite {inst['suite']!r} does not match the env's suite {env.suite.name!r}")
    return {"task_id": inst["task_id"], "init_state_id": inst["init_state_id"], "failure": inst["failure"]}
