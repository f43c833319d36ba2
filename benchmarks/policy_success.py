"""A policy's nominal success per LIBERO task over its init states (standard LIBERO, paper Sec. 4.1).

    python benchmarks/policy_success.py --suites Object                      # 10 tasks x 50 init states
    python benchmarks/policy_success.py --suites Object --tasks 0 --n-init 10 \
        --policy "reference,checkpoint=runs/policy/{suite}"
    python benchmarks/policy_success.py --suites Goal --publish    # + benchmarks/results/policy_success.md

Standard (un-injected) LIBERO ids, joint mode of Eq. (1) only (no recovery). One JSONL line per episode in
``runs/bench/policy_success.jsonl`` (resumable: finished (policy, suite, task, init) are skipped);
the per-task table with per-suite means is printed and written as markdown, and with ``--publish``
appended, with the command, date and policy fingerprints, to ``benchmarks/results/policy_success.md``.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

import tyro
from _publish import publish  # benchmarks/_publish.py

from b2ff_gym.jobs import chunk_jobs, load_done, run_jobs


@dataclasses.dataclass(frozen=True)
class Args:
    suites: tuple[str, ...] = ("Object", "Spatial", "Goal", "Long")  # suites to evaluate
    tasks: tuple[int, ...] = ()  # task ids (empty: all)
    n_init: int = 50  # init states per task (the first n)
    policy: str = "reference"  # policy spec (b2ff_policy.policies); default: the shipped checkpoints
    workers: int = 2  # processes (one env each)
    out: Path = Path("runs/bench/policy_success.jsonl")  # per-episode results (resumable)
    table: Path = Path("runs/bench/policy_success.md")  # per-task markdown table
    publish: bool = False  # append the table to benchmarks/results/policy_success.md


def _run_task(job: tuple[str, str, int, list[int]]) -> list[dict]:
    from b2ff_gym.env import B2FFLiberoEnv
    from b2ff_policy.policies import PolicySpec, fingerprint, make_policy
    from b2ff_policy.protocol import capabilities
    from b2ff_policy.rollout import run_policy_episode
    from b2ff_policy.runs import one_torch_thread

    one_torch_thread()
    spec, suite, task, inits = job
    policy = make_policy(spec, suite)
    sha = fingerprint(policy)["sha"]
    mode = capabilities(policy).obs_mode
    env = B2FFLiberoEnv(suite, obs_mode=mode, task_id=task, action_chunk=policy.chunk_length)
    rows = []
    for i in inits:
        t0 = time.perf_counter()
        ep = run_policy_episode(env, policy, {"task_id": task, "init_state_id": i})
        rows.append(
            {
                "policy": PolicySpec.parse(spec).label(suite),
                "policy_sha": sha,
                "suite": suite,
                "task_id": task,
                "init_state_id": i,
                "success": ep["success"],
                "steps": ep["steps"],
                "error": ep["error"],
                "seconds": round(time.perf_counter() - t0, 3),
            }
        )
    env.close()
    return rows


def _key(r: dict) -> tuple:
    return (r["policy"], r["suite"], r["task_id"], r["init_state_id"])


def main(args: Args) -> None:
    from b2ff_gym.suites import get_suite, num_tasks, task_meta
    from b2ff_policy.policies import PolicySpec, resolve_factory

    spec = PolicySpec.parse(args.policy)
    resolve_factory(spec.target)  # an unknown policy fails here, not in every worker
    done = load_done(args.out, _key)
    jobs = []
    for s in args.suites:
        name = get_suite(s).name
        label = spec.label(name)
        for t in args.tasks or range(num_tasks(name)):
            n = min(args.n_init, task_meta(name, t)["n_init_states"])
            todo = [i for i in range(n) if (label, name, t, i) not in done]
            jobs += [(args.policy, name, t, part) for part in chunk_jobs(todo, 1, 10)]
    total = sum(len(j[3]) for j in jobs)
    run_jobs(args.out, _run_task, jobs, total, workers=args.workers, desc="policy episodes", key=_key, done=done)
    lines = ["| suite | task | instruction | success | episodes | mean steps |", "|---|---|---|---|---|---|"]
    means, prints = [], []
    for s in args.suites:
        name = get_suite(s).name
        ckpt = spec.label(name)
        suite_rows = []
        for t in args.tasks or range(num_tasks(name)):
            n = min(args.n_init, task_meta(name, t)["n_init_states"])
            rs = [done[(ckpt, name, t, i)] for i in range(n) if (ckpt, name, t, i) in done]
            if not rs:
                continue
            suite_rows += rs
            sr = sum(r["success"] for r in rs) / len(rs)
            steps = sum(r["steps"] for r in rs) / len(rs)
            lines.append(f"| {s} | {t} | {task_meta(name, t)['instruction']} | {sr:.0%} | {len(rs)} | {steps:.0f} |")
        if suite_rows:
            sr = sum(r["success"] for r in suite_rows) / len(suite_rows)
            means.append(sr)
            shas = ", ".join(sorted({r.get("policy_sha", "?") for r in suite_rows}))
            prints.append(f"- {s}: `{ckpt}`, fingerprint `{shas}`")
            lines.append(f"| **{s}** | all | suite mean | **{sr:.1%}** | {len(suite_rows)} | |")
    if means:
        lines.append(f"| **all** | | mean over suites | **{sum(means) / len(means):.1%}** | | |")
    table = "\n".join(lines)
    print(table)
    args.table.write_text(table + "\n")
    if args.publish:
        path = publish("policy_success", "\n".join([*prints, "", table]), sys.argv)
        print(f"appended to {path}")


if __name__ == "__main__":
    main(tyro.cli(Args))
