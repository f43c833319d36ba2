"""Inject every committed instance under a hold-still policy; measure the validity guard (paper App. E).

    .venv/bin/python benchmarks/injection_validity.py [--suites Goal Object] [--splits test train] [--publish]

Per instance: whether a valid perturbation was found, after how many rejected directions, and the
applied value. Writes one JSONL record per instance (resumable: finished ids are skipped) and
prints acceptance per suite / type / bin (``--publish``: also appended, with the command and date, to
``benchmarks/results/injection_validity.md``). The policy holds still, so this measures the guard on
the initial scene; acceptance mid-manipulation is measured with the scripted expert
(``b2ff label-instances``, ``b2ff_gym/data/instances/acceptance.json``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import defaultdict
from pathlib import Path

import gymnasium as gym
import numpy as np
from _publish import publish  # benchmarks/_publish.py
from tqdm import tqdm

import b2ff_gym
from b2ff_gym.instances import SPLITS

HOLD = np.array([0, 0, 0, 0, 0, 0, -1], np.float32)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--suites", nargs="+", default=list(b2ff_gym.SUITES))
    p.add_argument("--splits", nargs="+", default=list(SPLITS))
    p.add_argument("--out", type=Path, default=Path("runs/bench/injection_validity.jsonl"))
    p.add_argument("--publish", action="store_true", help="append the table to benchmarks/results/")
    args = p.parse_args()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    done = set()
    if args.out.exists():
        done = {json.loads(line)["id"] for line in args.out.read_text().splitlines() if line.strip()}
    for suite in args.suites:
        todo = [i for s in args.splits for i in b2ff_gym.load_instances(suite, s) if i["id"] not in done]
        todo.sort(key=lambda i: i["task_id"])  # one model build per task
        env = gym.make(b2ff_gym.env_id(suite, True), obs_mode="state")
        with args.out.open("a") as f:
            for inst in tqdm(todo, desc=suite):
                t0 = time.perf_counter()
                env.reset(seed=0, options={"instance": inst})
                info = {}
                for _ in range(inst["failure"]["step"]):
                    _, _, term, trunc, info = env.step(HOLD)
                    if term or trunc:
                        break
                fi = info["failure"]
                rec = {
                    "id": inst["id"],
                    "suite": suite,
                    "task_id": inst["task_id"],
                    "type": fi["type"],
                    "bin": fi["bin"],
                    "injected": fi["injected"],
                    "rejected_directions": len(fi.get("attempts", [])),
                    "reasons": [a["rejected"] for a in fi.get("attempts", [])],
                    "applied": fi.get("applied"),
                    "object": fi.get("object"),
                    "wall_s": round(time.perf_counter() - t0, 3),
                }
                f.write(json.dumps(rec) + "\n")
                f.flush()
        env.close()
    table = summarize(args.out)
    if args.publish:
        print(f"appended to {publish('injection_validity', table, sys.argv)}")


def summarize(path: Path) -> str:
    """Print and return the acceptance table per suite / type / bin."""
    recs = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    table: dict[tuple, list] = defaultdict(list)
    for r in recs:
        table[(r["suite"], r["type"], r["bin"])].append(r)
    lines = ["| suite | type | bin | n | injected | first try | mean rejected |", "|---|---|---|---|---|---|---|"]
    for key in sorted(table):
        rs = table[key]
        inj = sum(r["injected"] for r in rs)
        first = sum(r["injected"] and r["rejected_directions"] == 0 for r in rs)
        rej = np.mean([r["rejected_directions"] for r in rs])
        share = f"{inj} ({100 * inj / len(rs):.0f} %)"
        lines.append(f"| {key[0]} | {key[1]} | {key[2]} | {len(rs)} | {share} | {first} | {rej:.2f} |")
    print("\n".join(lines))
    return "\n".join(lines)


if __name__ == "__main__":
    main()
