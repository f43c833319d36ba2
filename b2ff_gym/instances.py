"""Held-out perturbation instances (paper App. E): fixed (task, init state, failure) episodes.

Every method is evaluated on the same instances. Per suite: a ``test`` split of 150 episodes (50 per
failure type, bins balanced within a type, spread over the tasks) and a ``train`` split of 100 whose
init-state ids never appear in ``test`` for the same task. Files are generated deterministically by
``b2ff make-instances`` (or ``python -m b2ff_gym.instances``) and committed.

``object: null`` means "the task's goal object not yet in its goal state" (resolved at injection).
``recoverable: null`` is left for the scripted-expert issue to fill in.

The ``standard`` split is not a file: every task's 50 standard LIBERO init states with no failure
(``failure: null``), the paper's standard-LIBERO column, interleaved over tasks so a prefix covers them all.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from b2ff_gym.failures import FAILURE_BINS, FAILURE_TYPES, OBJECT_TYPES, parse_failure
from b2ff_gym.suites import DATA_DIR, SUITES, get_suite, num_tasks, task_meta

INSTANCE_DIR = DATA_DIR / "instances"
SPLITS: dict[str, int] = {"test": 150, "train": 100}
STANDARD = "standard"  # the standard init states without a failure (generated, not committed)
NO_FAILURE = "none"  # the failure type of a standard instance, in rows and tables
INSTANCE_SEED = 20261213  # fixed: the committed files are a function of this seed only
TEST_POOL_FRACTION = 0.5  # per task, the first half of a seeded permutation of init ids is test-only


def instance_path(suite: str, split: str) -> Path:
    return INSTANCE_DIR / f"{get_suite(suite).name.lower()}_{split}.jsonl"


def _split_counts(total: int, parts: int) -> list[int]:
    return [total // parts + (1 if i < total % parts else 0) for i in range(parts)]


def generate_instances(suite: str, split: str, seed: int = INSTANCE_SEED) -> list[dict[str, Any]]:
    """The instances of one suite and split, as a pure function of ``seed``."""
    if split not in SPLITS:
        raise ValueError(f"split {split!r} is not one of {', '.join(SPLITS)}")
    spec = get_suite(suite)
    suite_idx = list(SUITES).index(spec.name)
    rng = np.random.default_rng([seed, suite_idx, list(SPLITS).index(split)])
    pool_rng = np.random.default_rng([seed, suite_idx])  # shared by both splits: disjoint init ids
    n_tasks = num_tasks(spec.name)
    pools: dict[int, list[int]] = {}
    for t in range(n_tasks):
        n_init = task_meta(spec.name, t)["n_init_states"]
        perm = [int(i) for i in pool_rng.permutation(n_init)]
        cut = int(n_init * TEST_POOL_FRACTION)
        pools[t] = perm[:cut] if split == "test" else perm[cut:]
    used: dict[int, int] = dict.fromkeys(range(n_tasks), 0)

    out: list[dict[str, Any]] = []
    for ftype, n_type in zip(FAILURE_TYPES, _split_counts(SPLITS[split], len(FAILURE_TYPES)), strict=True):
        tasks = [
            t
            for t in range(n_tasks)
            if ftype not in OBJECT_TYPES
            or any(
                len(p) == 3 and p[1] in task_meta(spec.name, t)["objects"]
                for p in task_meta(spec.name, t)["goal_state"]
            )
        ]
        bins = [b for b, n in enumerate(_split_counts(n_type, len(FAILURE_BINS[ftype]))) for _ in range(n)]
        order = rng.permutation(len(bins))
        for k, j in enumerate(order):
            task_id = tasks[k % len(tasks)]
            pool = pools[task_id]
            init_id = pool[used[task_id] % len(pool)]
            used[task_id] += 1
            failure = parse_failure(
                {"type": ftype, "bin": bins[j]},
                rng,
                step_range=spec.failure_step_range,
                max_step=spec.max_episode_steps,
            ).to_dict()
            failure["object"] = None
            out.append(
                {
                    "id": f"{spec.name.lower()}-{split}-{len(out):03d}",
                    "suite": spec.name,
                    "split": split,
                    "task_id": task_id,
                    "init_state_id": init_id,
                    "failure": failure,
                    "recoverable": None,
                }
            )
    return out


def write_instances(seed: int = INSTANCE_SEED) -> list[Path]:
    """Regenerate every committed instance file."""
    INSTANCE_DIR.mkdir(parents=True, exist_ok=True)
    paths = []
    for suite in SUITES:
        for split in SPLITS:
            path = instance_path(suite, split)
            path.write_text(
                "".join(json.dumps(i, sort_keys=True) + "\n" for i in generate_instances(suite, split, seed))
            )
            paths.append(path)
    return paths


def load_instances(suite: str, split: str = "test") -> list[dict[str, Any]]:
    """Committed instances of ``suite`` (``Goal`` / ``libero_goal``) and ``split`` (test / train).

    Pass one to ``env.reset(options={"instance": inst})``. ``standard``: ``standard_instances``.
    """
    if split == STANDARD:
        return standard_instances(suite)
    if split not in SPLITS:
        raise ValueError(f"split {split!r} is not one of {', '.join([*SPLITS, STANDARD])}")
    path = instance_path(suite, split)
    if not path.exists():
        raise FileNotFoundError(f"{path} is missing; run `b2ff make-instances`")
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def standard_instances(suite: str) -> list[dict[str, Any]]:
    """Every task's standard init states as failure-free instances, init-major (init 0 of every task first)."""
    name = get_suite(suite).name
    n_tasks = num_tasks(name)
    n_init = max(task_meta(name, t)["n_init_states"] for t in range(n_tasks))
    return [
        {
            "id": f"{name.lower()}-standard-t{t}-i{i:02d}",
            "suite": name,
            "split": STANDARD,
            "task_id": t,
            "init_state_id": i,
            "failure": None,
            "recoverable": True,
        }
        for i in range(n_init)
        for t in range(n_tasks)
        if i < task_meta(name, t)["n_init_states"]
    ]


def failure_of(inst: dict[str, Any]) -> tuple[str, int | None]:
    """An instance's (failure type, bin); a standard instance's is (``NO_FAILURE``, None)."""
    f = inst.get("failure")
    return (NO_FAILURE, None) if f is None else (str(f["type"]), f.get("bin"))


if __name__ == "__main__":
    for p in write_instances():
        print(f"wrote {p}")
