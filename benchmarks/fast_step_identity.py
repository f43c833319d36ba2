"""The fast LIBERO step is bitwise LIBERO's own, at scale (the CI sample is ``tests/b2ff_gym/test_fast_step.py``).

    .venv/bin/python benchmarks/fast_step_identity.py [--suites Object Spatial Goal Long] [--tasks-per-suite 10]
        [--instances-per-suite 12] [--rgb-per-suite 2] [--out runs/bench/fast_step_identity.jsonl]

Per suite, in lockstep (``b2ff_gym.fast_step_check``; a reference env on LIBERO's step and a fast one):
  * every task (up to ``--tasks-per-suite``) with the scripted expert from two init states, the second with
    a snapshot at step 40 and a random-action branch from it;
  * ``--instances-per-suite`` committed held-out instances (``test`` split, every failure type, bins spread),
    alternately with the expert and random actions, each with a branch after the injection step;
  * ``--rgb-per-suite`` instances in rgb+state with action_chunk=10 (images compared too).
After every step: observations, reward, flags, info, MuJoCo state, sensors and env snapshot, bit for bit.
One JSONL row per episode (resumable: done rows are skipped), and a dated summary appended to
``benchmarks/results/fast_step_identity.md``.
"""

from __future__ import annotations

import argparse
import datetime
import json
import sys
import time
from pathlib import Path

import mujoco
from tqdm import tqdm

import b2ff_gym
from b2ff_gym.fast_step_check import Episode, Lockstep
from b2ff_gym.suites import num_tasks


def _jobs(suite: str, args: argparse.Namespace) -> list[tuple[str, str, Episode]]:
    """(key, env kind, episode) for one suite."""
    jobs = []
    for task in range(min(args.tasks_per_suite, num_tasks(suite))):
        jobs.append((f"{suite}/t{task}/expert", "state", Episode({"task_id": task, "init_state_id": 0}, "expert", 150)))
        ep = Episode({"task_id": task, "init_state_id": 1}, "expert", 100, seed=task, branch_at=40)
        jobs.append((f"{suite}/t{task}/expert-branch", "state", ep))
    insts = b2ff_gym.load_instances(suite, "test")
    stride = max(len(insts) // max(args.instances_per_suite, 1), 1)
    for k, inst in enumerate(insts[::stride][: args.instances_per_suite]):
        actions = "expert" if k % 2 == 0 else "random"
        branch = inst["failure"]["step"] + 15  # sim steps: after the injection
        ep = Episode({"instance": inst}, actions, branch + 60, seed=k, branch_at=branch)
        jobs.append((f"{suite}/{inst['id']}/{actions}", "state", ep))
    for k, inst in enumerate(insts[stride // 2 :: stride][: args.rgb_per_suite]):
        steps = inst["failure"]["step"] // 10 + 6
        ep = Episode({"instance": inst}, "random", steps, seed=k, branch_at=steps - 3)
        jobs.append((f"{suite}/{inst['id']}/rgb-chunk", "rgb", ep))
    return jobs


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--suites", nargs="+", default=["Object", "Spatial", "Goal", "Long"])
    p.add_argument("--tasks-per-suite", type=int, default=10)
    p.add_argument("--instances-per-suite", type=int, default=12)
    p.add_argument("--rgb-per-suite", type=int, default=2)
    p.add_argument("--out", type=Path, default=Path("runs/bench/fast_step_identity.jsonl"))
    p.add_argument("--results", type=Path, default=Path("benchmarks/results/fast_step_identity.md"))
    args = p.parse_args()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    done = {}
    if args.out.exists():
        for line in args.out.read_text().splitlines():
            if line.strip():
                row = json.loads(line)
                done[row["key"]] = row
    t_start = time.time()
    for suite in args.suites:
        jobs = [j for j in _jobs(suite, args) if j[0] not in done]
        envs: dict[str, Lockstep] = {}
        for key, kind, ep in tqdm(jobs, desc=f"{suite} lockstep", unit="ep"):
            if kind not in envs:
                kw = {"obs_mode": "state"} if kind == "state" else {"obs_mode": "rgb+state", "action_chunk": 10}
                envs[kind] = Lockstep(suite, inject=True, **kw)
            ls = envs[kind]
            before, t0 = ls.compared, time.perf_counter()
            try:
                out = ls.run(ep)
                row = {"key": key, "identical": True, **out}
            except AssertionError as e:
                row = {"key": key, "identical": False, "difference": str(e)}
            row.update({"suite": suite, "kind": kind, "actions": ep.actions, "compared": ls.compared - before})
            row["wall_s"] = round(time.perf_counter() - t0, 2)
            stats = ls.fast.raw_env.env._b2ff_fast_step.stats
            row["fast_stats"] = dict(stats)
            with args.out.open("a") as f:
                f.write(json.dumps(row, default=str) + "\n")
            done[key] = row
        for ls in envs.values():
            ls.close()
    rows = [r for r in done.values() if r["suite"] in args.suites]
    lines = [
        "| suite | episodes | identical | comparisons | expert / random / rgb | restore branches "
        "| injected failures (types) |"
    ]
    lines.append("|---|---|---|---|---|---|---|")
    for suite in args.suites:
        rs = [r for r in rows if r["suite"] == suite]
        inj = [r["failure"]["type"] for r in rs if (r.get("failure") or {}).get("injected")]
        kinds = (
            sum(r["actions"] == "expert" for r in rs),
            sum(r["actions"] == "random" and r["kind"] == "state" for r in rs),
            sum(r["kind"] == "rgb" for r in rs),
        )
        types = ", ".join(f"{t} {inj.count(t)}" for t in sorted(set(inj)))
        lines.append(
            f"| {suite} | {len(rs)} | {sum(r['identical'] for r in rs)} | {sum(r['compared'] for r in rs)} "
            f"| {kinds[0]} / {kinds[1]} / {kinds[2]} | {sum(bool(r.get('branched')) for r in rs)} "
            f"| {len(inj)} ({types}) |"
        )
    bad = [r for r in rows if not r["identical"]]
    lines.append(f"\n{len(rows) - len(bad)} of {len(rows)} episodes bitwise identical (mujoco {mujoco.__version__}).")
    for r in bad:
        lines.append(f"- {r['key']}: {r['difference']}")
    print("\n".join(lines))
    stamp = datetime.datetime.now().strftime("%Y-%m-%d %H:%M")
    args.results.parent.mkdir(parents=True, exist_ok=True)
    with args.results.open("a") as f:
        cmd = " ".join(["python", *sys.argv])
        f.write(f"\n## {stamp}: `{cmd}` ({time.time() - t_start:.0f} s)\n\n" + "\n".join(lines) + "\n")
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()
