"""No-recovery baseline: the frozen policy alone on the injected ``test`` instances (issue 4, sec. 3;
the paper's UD-VLA falls from 91.3% to 56.3% here).

    python benchmarks/no_recovery.py                                  # every suite with a shipped checkpoint
    python benchmarks/no_recovery.py --suites Object --checkpoints runs/policy/Object

Runs the ``no-fix`` rule (the RecoveryWrapper never intervenes, so this is the policy's own nominal
loop through the same harness the leaderboard uses). One JSONL line per episode in
``runs/bench/no_recovery.jsonl`` (resumable); writes ``runs/bench/no_recovery.md`` with success per
suite x failure type and per magnitude bin, and how often the failure was actually injected (an
episode that ends before the injection step never meets its failure).
"""

from __future__ import annotations

import dataclasses
from collections import defaultdict
from pathlib import Path

import tyro
from _resumable import load_done, run_jobs
from recovery_probe import _run

TYPES = ("gripper_xy", "object_xy", "object_laydown")


@dataclasses.dataclass(frozen=True)
class Args:
    suites: tuple[str, ...] = ()  # default: every suite with a shipped checkpoint
    checkpoints: tuple[Path, ...] = ()  # one per suite (default: the shipped ones)
    split: str = "test"
    seed: int = 0
    workers: int = 2
    out: Path = Path("runs/bench/no_recovery.jsonl")


def _key(r: dict) -> tuple:
    return (r["checkpoint"], r["instance"], r["seed"])


def _pct(v: list[bool]) -> str:
    return f"{sum(v) / len(v):.1%} ({sum(v)}/{len(v)})" if v else "-"


def main(args: Args) -> None:
    from b2ff_gym.instances import load_instances
    from b2ff_gym.suites import SUITES, get_suite
    from b2ff_policy.reference.policy import CHECKPOINTS, shipped_checkpoint

    suites = [get_suite(s).name for s in args.suites] or [
        s for s in SUITES if (CHECKPOINTS / s / "config.json").exists()
    ]
    if args.checkpoints and len(args.checkpoints) != len(suites):
        raise SystemExit(f"give one checkpoint per suite ({len(suites)}), not {len(args.checkpoints)}")
    ckpts = {
        s: str(c) for s, c in zip(suites, args.checkpoints or [shipped_checkpoint(s) for s in suites], strict=True)
    }
    done = load_done(args.out, _key)
    jobs, insts = [], {}
    for s in suites:
        insts[s] = load_instances(s, args.split)
        todo = [i for i in insts[s] if (ckpts[s], i["id"], args.seed) not in done]
        jobs += [(ckpts[s], "no-fix", s, todo[k : k + 5], args.seed) for k in range(0, len(todo), 5)]
    total = sum(len(j[3]) for j in jobs)
    run_jobs(args.out, _run, jobs, total, workers=args.workers, desc="no-recovery episodes", key=_key, done=done)

    lines = [
        f"# No recovery on the injected `{args.split}` instances (seed {args.seed})",
        "",
        "The frozen policy alone (`no-fix` rule). Success per failure type; *injected*: episodes in which the",
        "failure actually happened (the rest ended before its step).",
        "",
        "| suite | checkpoint | all | " + " | ".join(TYPES) + " | injected |",
        "|---|---|---|" + "---|" * len(TYPES) + "---|",
    ]
    by_bin: dict[tuple[str, str, int], list[bool]] = defaultdict(list)
    for s in suites:
        rows = [done[(ckpts[s], i["id"], args.seed)] for i in insts[s] if (ckpts[s], i["id"], args.seed) in done]
        cells = [_pct([r["success"] for r in rows])]
        cells += [_pct([r["success"] for r in rows if r["type"] == t]) for t in TYPES]
        cells.append(_pct([r["injected"] for r in rows]))
        lines.append(f"| {s} | `{ckpts[s]}` | " + " | ".join(cells) + " |")
        for r in rows:
            by_bin[(s, r["type"], r["bin"])].append(r["success"])
    lines += ["", "Per magnitude bin (App. E):", "", "| suite | type | bin | success |", "|---|---|---|---|"]
    for (s, t, b), v in sorted(by_bin.items()):
        lines.append(f"| {s} | {t} | {b} | {_pct(v)} |")
    md = args.out.with_suffix(".md")
    md.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    print(f"wrote {md}")


if __name__ == "__main__":
    main(tyro.cli(Args))
