"""Which held-out instances are *recoverable*: the scripted expert still completes the task (paper App. E).

Paper Sec. 4.1 evaluates only recoverable failures ("the task remains physically feasible"). Our
checkable definition: run the privileged expert nominally, inject the instance's failure at its step
(the env does it), let the expert go on; recoverable = the episode ends in success.

Labelled splits keep only recoverable instances. An unrecoverable (or un-injectable) instance ``k``
is replaced by a deterministic candidate stream ``k, r = 1, 2, ...`` drawn with the same failure type
and bin, so each suite's ``test`` split stays 150 episodes balanced over types and bins (``train``
100). Results are cached per candidate in a JSONL file, so an interrupted labelling resumes.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from pathlib import Path
from typing import Annotated, Any

import numpy as np

from b2ff_gym.failures import OBJECT_TYPES, parse_failure
from b2ff_gym.flags import shown_default
from b2ff_gym.instances import (
    INSTANCE_DIR,
    INSTANCE_SEED,
    SPLITS,
    TEST_POOL_FRACTION,
    generate_instances,
    instance_path,
)
from b2ff_gym.jobs import chunk_jobs, load_done, run_jobs
from b2ff_gym.suites import SUITES, get_suite, num_tasks, task_meta

MAX_ROUNDS = 8  # replacement candidates per slot before the slot is reported unfilled


@dataclasses.dataclass(frozen=True)
class LabelConfig:
    """Label every held-out instance with the expert's recovery; replace unrecoverable ones."""

    suites: tuple[str, ...] = tuple(SUITES)  # suites to label
    splits: tuple[str, ...] = tuple(SPLITS)  # test and train
    workers: int = 2  # processes, one env each
    seed: int = INSTANCE_SEED  # the committed files' seed
    cache: Path = Path("runs/instances/recoverability.jsonl")  # per-candidate results (resumable)
    # write the labelled files into b2ff_gym/data/instances/ (the benchmark's committed instances); off: the
    # statistics only, so that no run rewrites package data unless asked
    write: bool = False
    # "Suite:task" whose cached results are recomputed (after an expert change)
    refresh: Annotated[tuple[str, ...], shown_default("none")] = ()


def _key(inst: dict[str, Any]) -> str:
    blob = json.dumps({k: inst[k] for k in ("suite", "task_id", "init_state_id", "failure")}, sort_keys=True)
    return hashlib.sha1(blob.encode()).hexdigest()[:16]


def candidate(base: dict[str, Any], k: int, r: int, seed: int = INSTANCE_SEED) -> dict[str, Any]:
    """Replacement ``r`` (0 = the base instance) of slot ``k``: same type and bin, another task /
    init state / failure draw (tasks cycle; init states from the split's own pool half)."""
    if r == 0:
        return dict(base)
    spec = get_suite(base["suite"])
    suite_idx = list(SUITES).index(spec.name)
    rng = np.random.default_rng([seed, suite_idx, list(SPLITS).index(base["split"]), k, r])
    ftype, fbin = base["failure"]["type"], base["failure"]["bin"]
    from b2ff_gym.inject import goal_objects

    tasks = [
        t for t in range(num_tasks(spec.name)) if ftype not in OBJECT_TYPES or goal_objects(task_meta(spec.name, t))
    ]
    task_id = tasks[(tasks.index(base["task_id"]) + r) % len(tasks)] if base["task_id"] in tasks else tasks[0]
    n_init = task_meta(spec.name, task_id)["n_init_states"]
    # the split's half of the init ids (the same seeded permutation as instances.generate_instances)
    pool_rng = np.random.default_rng([seed, suite_idx])
    perm = None
    for t in range(task_id + 1):
        perm = [int(i) for i in pool_rng.permutation(task_meta(spec.name, t)["n_init_states"])]
    assert perm is not None
    cut = int(n_init * TEST_POOL_FRACTION)
    pool = perm[:cut] if base["split"] == "test" else perm[cut:]
    failure = parse_failure(
        {"type": ftype, "bin": fbin}, rng, step_range=spec.failure_step_range, max_step=spec.max_episode_steps
    ).to_dict()
    failure["object"] = None
    return {
        **base,
        "task_id": task_id,
        "init_state_id": int(pool[int(rng.integers(len(pool)))]),
        "failure": failure,
        "replaces": r,
    }


def expert_recovers(env: Any, inst: dict[str, Any]) -> dict[str, Any]:
    """Run the expert through one instance on an ``-Inject-`` env (single-step actions)."""
    from b2ff_gym.expert import ScriptedExpert

    obs, info = env.reset(
        seed=0, options={"instance": {k: inst[k] for k in ("suite", "task_id", "init_state_id", "failure")}}
    )
    expert = ScriptedExpert(env)
    steps, term, trunc = 0, False, False
    while not (term or trunc):
        obs, _, term, trunc, info = env.step(expert.act(obs))
        steps += 1
    f = info.get("failure") or {}
    return {
        "success": bool(term),
        "injected": bool(f.get("injected")),
        "steps": steps,
        "phase": expert.phase,
        "success_before_failure": bool(term) and not f.get("injected"),
    }


def _work(job: tuple[str, list[dict[str, Any]]]) -> list[dict[str, Any]]:
    from b2ff_gym.env import B2FFLiberoEnv

    suite, insts = job
    env = B2FFLiberoEnv(suite, inject=True, obs_mode="state")
    out = []
    for inst in insts:
        t0 = time.perf_counter()
        try:
            res = expert_recovers(env, inst)
        except (ValueError, AssertionError) as err:  # the expert gave up (no skill, no free spot): recorded
            res = {"success": False, "injected": False, "steps": 0, "phase": f"error: {err}"}
        # recoverable: injected, then the expert finished the task (success before the injection
        # step means the failure never happened: not a usable instance either)
        res["recoverable"] = res["success"] and res["injected"]
        row = {"key": _key(inst), "suite": suite, "task_id": inst["task_id"], **res}
        out.append({**row, "seconds": round(time.perf_counter() - t0, 2)})
    env.close()
    return out


def label_instances(cfg: LabelConfig) -> dict[str, Any]:
    """Label / replace instances for the chosen suites and splits; returns acceptance statistics."""
    cache = load_done(cfg.cache, lambda row: row["key"])
    refresh = set()
    for item in cfg.refresh:
        name, _, task = item.partition(":")
        if not task.isdigit():
            raise ValueError(f"refresh entries look like 'Goal:3', got {item!r}")
        refresh.add((get_suite(name).name, int(task)))
    fresh: set[str] = set()  # keys computed in this run

    def mark_fresh(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
        fresh.update(r["key"] for r in rows)
        return rows

    def stale(c: dict[str, Any]) -> bool:
        k = _key(c)
        return k not in cache or ((c["suite"], c["task_id"]) in refresh and k not in fresh)

    stats: dict[str, Any] = {}
    for s in cfg.suites:
        suite = get_suite(s).name
        for split in cfg.splits:
            base = generate_instances(suite, split, cfg.seed)
            chosen: list[dict[str, Any] | None] = [None] * len(base)
            tried: dict[str, list[bool]] = {}
            reasons: dict[str, dict[str, int]] = {}
            for r in range(MAX_ROUNDS):
                cands = [(k, candidate(b, k, r, cfg.seed)) for k, b in enumerate(base) if chosen[k] is None]
                if not cands:
                    break
                todo = [c for _, c in cands if stale(c)]
                by_task: dict[int, list[dict[str, Any]]] = {}
                for c in todo:
                    by_task.setdefault(c["task_id"], []).append(c)
                jobs = [(suite, part) for v in by_task.values() for part in chunk_jobs(v, 1, 8)]
                run_jobs(
                    cfg.cache,
                    _work,
                    jobs,
                    len(todo),
                    workers=cfg.workers,
                    desc=f"recoverable {suite}/{split} round {r}",
                    unit="inst",
                    on_rows=mark_fresh,
                    key=lambda row: row["key"],
                    done=cache,  # a later line of the cache file wins on reload
                )
                for k, c in cands:
                    res = cache[_key(c)]
                    slot = f"{c['failure']['type']}/bin{c['failure']['bin']}"
                    tried.setdefault(slot, []).append(bool(res["recoverable"]))
                    why = (
                        "recovered"
                        if res["recoverable"]
                        else ("not_injected" if not res["injected"] else "expert_failed")
                    )
                    reasons.setdefault(slot, {}).setdefault(why, 0)
                    reasons[slot][why] += 1
                    if res["recoverable"]:
                        chosen[k] = {**c, "recoverable": True, "expert_steps": res["steps"]}
            unfilled = [base[k]["id"] for k in range(len(base)) if chosen[k] is None]
            kept_tasks = {c["task_id"] for c in chosen if c is not None} | {
                base[k]["task_id"] for k in range(len(base)) if chosen[k] is None
            }

            stats[f"{suite}/{split}"] = {
                "tasks_missing": sorted(set(range(num_tasks(suite))) - kept_tasks),
                "acceptance": {slot: round(sum(v) / len(v), 3) for slot, v in sorted(tried.items())},
                "candidates": {slot: len(v) for slot, v in sorted(tried.items())},
                "outcomes": {slot: reasons[slot] for slot in sorted(reasons)},
                "replaced": sum(1 for c in chosen if c is not None and c.get("replaces")),
                "unfilled": unfilled,
            }
            if cfg.write:
                rows = []
                for k, c in enumerate(chosen):
                    if c is None:  # kept, marked: an evaluation must not count it as recoverable
                        rows.append({**base[k], "recoverable": False})
                    else:
                        rows.append(c)
                instance_path(suite, split).write_text("".join(json.dumps(x, sort_keys=True) + "\n" for x in rows))
    if cfg.write:
        p = INSTANCE_DIR / "acceptance.json"
        old = json.loads(p.read_text()) if p.exists() else {}
        old.update(stats)
        p.write_text(json.dumps(old, indent=1, sort_keys=True) + "\n")
    return stats
