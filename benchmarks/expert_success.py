"""Scripted-expert success per LIBERO task over its init states (the expert that decides which failures
are recoverable, paper Sec. 4.1, App. E).

    python benchmarks/expert_success.py                       # all 40 tasks x 50 init states
    python benchmarks/expert_success.py --suites Goal --tasks 0 7 --n-init 10
    python benchmarks/expert_success.py --suites Goal --tasks 3 --publish   # + benchmarks/results/expert_success.md

Each episode is one JSONL line in ``runs/bench/expert_success.jsonl`` (resumable: finished
(suite, task, init) triples are skipped); the per-task table is printed and written as markdown, and with
``--publish`` appended, with the command and date, to ``benchmarks/results/expert_success.md``.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

import tyro
from _publish import publish  # benchmarks/_publish.py

from b2ff_gym.jobs import chunk_jobs, load_done, run_jobs


@dataclasses.dataclass(frozen=True)
class Args:
    suites: tuple[str, ...] = ("Object", "Spatial", "Goal", "Long")  # suites to sweep
    tasks: tuple[int, ...] = ()  # task ids (empty: all tasks of each suite)
    n_init: int = 50  # init states per task (the first n)
    workers: int = 2  # processes (one env each)
    out: Path = Path("runs/bench/expert_success.jsonl")  # per-episode results (resumable)
    table: Path = Path("runs/bench/expert_success.md")  # per-task markdown table
    # tabulate a clean collection instead of running: `b2ff collect-demos` pass 0 runs the same noise-free
    # expert on init states 0..n-1 in order, so its sidecars are this sweep (no episode is run twice)
    from_demos: Path | None = None
    publish: bool = False  # append the table to benchmarks/results/expert_success.md


def _run_task(job: tuple[str, int, list[int]]) -> list[dict]:
    from b2ff_gym.env import B2FFLiberoEnv
    from b2ff_gym.expert import run_expert_episode

    suite, task, inits = job
    env = B2FFLiberoEnv(suite, obs_mode="state", task_id=task)
    rows = []
    for i in inits:
        t0 = time.perf_counter()
        try:
            ep = run_expert_episode(env, {"task_id": task, "init_state_id": i})
        except (ValueError, NotImplementedError) as err:  # a task the expert cannot do is a failure, recorded
            ep = {"success": False, "steps": 0, "phase": f"error: {err}"}
        rows.append(
            {
                "suite": suite,
                "task_id": task,
                "init_state_id": i,
                "success": ep["success"],
                "steps": ep["steps"],
                "phase": ep["phase"],
                "seconds": round(time.perf_counter() - t0, 3),
            }
        )
    env.close()
    return rows


def _key(r: dict) -> tuple:
    return (r["suite"], r["task_id"], r["init_state_id"])


def main(args: Args) -> None:
    from b2ff_gym.suites import get_suite, num_tasks, task_meta

    args.out.parent.mkdir(parents=True, exist_ok=True)
    done = {}
    if args.from_demos is not None:
        for s in args.suites:
            name = get_suite(s).name
            for p in sorted((args.from_demos / "shards" / name).glob("*.json")):
                r = json.loads(p.read_text())
                if r["attempt"] == 0 and r["noise_std"] == 0.0 and r.get("placement_seed") is None:
                    done[(name, r["task_id"], r["init_state_id"])] = {**r, "phase": "", "source": str(p)}
        if not done:
            raise SystemExit(f"no clean pass-0 sidecars under {args.from_demos}/shards/<suite>/")
        _table(args, done)
        return
    done = load_done(args.out, _key)
    jobs = []
    for s in args.suites:
        name = get_suite(s).name
        for t in args.tasks or range(num_tasks(name)):
            n = min(args.n_init, task_meta(name, t)["n_init_states"])
            todo = [i for i in range(n) if (name, t, i) not in done]
            # chunks of 10 episodes: results land often (resumable) and both workers stay busy
            jobs += [(name, t, part) for part in chunk_jobs(todo, 1, 10)]
    total = sum(len(j[2]) for j in jobs)
    run_jobs(args.out, _run_task, jobs, total, workers=args.workers, desc="expert episodes", key=_key, done=done)
    _table(args, done)


def _table(args: Args, done: dict) -> None:
    from b2ff_gym.suites import get_suite, num_tasks, task_meta

    lines = [
        "| suite | task | instruction | success | episodes | mean steps | s / episode |",
        "|---|---|---|---|---|---|---|",
    ]
    per_suite: dict[str, list[dict]] = {}
    for s in args.suites:
        name = get_suite(s).name
        for t in args.tasks or range(num_tasks(name)):
            n = min(args.n_init, task_meta(name, t)["n_init_states"])
            rs = [done[(name, t, i)] for i in range(n) if (name, t, i) in done]
            per_suite.setdefault(s, []).extend(rs)
            if not rs:
                continue
            sr = sum(r["success"] for r in rs) / len(rs)
            steps = sum(r["steps"] for r in rs) / len(rs)
            sec = sum(r["seconds"] for r in rs) / len(rs)
            flag = "" if sr >= 0.9 else (" (below 90%)" if sr >= 0.7 else " (DEFECT: below 70%)")
            lines.append(
                f"| {s} | {t} | {task_meta(name, t)['instruction']} | {sr:.0%}{flag} | {len(rs)} "
                f"| {steps:.0f} | {sec:.2f} |"
            )
    for s, rs in per_suite.items():  # per-suite mean over the episodes above
        if rs:
            lines.append(f"| {s} | all | suite mean | {sum(r['success'] for r in rs) / len(rs):.0%} | {len(rs)} | | |")
    table = "\n".join(lines)
    print(table)
    args.table.write_text(table + "\n")
    if args.publish:
        print(f"appended to {publish('expert_success', table, sys.argv)}")


if __name__ == "__main__":
    main(tyro.cli(Args))
