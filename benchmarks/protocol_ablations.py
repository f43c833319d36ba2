"""Protocol ablations (paper App. G) on failure-injected Goal: the recovery window W in {2, 4, 5} and the
trigger delay in {0, 10, 20, 30, 40} env steps (``delayed``), with the shipped selector (``b2ff``) and the
candidate oracle, on 50 test instances, draw 0, as the paper does; beyond the paper, re-triggering (a
second window after the first, ``--recovery.retrigger``) against one window, with the online trigger.

    python benchmarks/protocol_ablations.py [--suite Goal --n 50] [--publish]

Each setting is one resumable ``b2ff leaderboard`` run in ``<out>/<setting>`` (delay 0 is the controlled
W = 5 run); ``--no-run`` reads them as they are.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import tyro
from _board_run import run_board  # benchmarks/_board_run.py
from _publish import show  # benchmarks/_publish.py


@dataclasses.dataclass(frozen=True)
class Args:
    suite: str = "Goal"
    n: int = 50  # test instances (balanced over failure types)
    windows: tuple[int, ...] = (2, 4, 5)
    delays: tuple[int, ...] = (10, 20, 30, 40)  # env steps; 0 is the controlled trigger (the W = 5 run)
    retrigger: bool = True  # also the online trigger with one window against re-triggering
    workers: int = 2
    out: Path = Path("runs/protocol_ablations")
    run: bool = True
    publish: bool = False


def settings(args: Args) -> list[tuple[str, str, list[str], tuple[str, ...]]]:
    """(name, what it varies, extra leaderboard flags, rule labels read) per setting."""
    out = [(f"W{w}", f"window W = {w}", ["--recovery.window", str(w)], ("b2ff", "oracle")) for w in args.windows]
    out += [
        (
            f"delay{d}",
            f"trigger delay {d} steps",
            ["--trigger", "delayed", "--trigger-delay", str(d), "--no-controlled-rows"],
            ("b2ff@delayed", "oracle@delayed"),
        )
        for d in args.delays
    ]
    if args.retrigger:
        on = ["--trigger", "online", "--no-controlled-rows"]
        out += [("online_once", "online trigger, one window", on, ("b2ff@online",))]
        out += [("online_retrigger", "online trigger, re-triggering", [*on, "--recovery.retrigger"], ("b2ff@online",))]
    return out


def _rows(run: Path) -> list[dict]:
    """A setting's injected rows of draw 0."""
    rows = [json.loads(x) for x in (run / "episodes.jsonl").read_text().splitlines() if x.strip()]
    return [r for r in rows if r["injected"] and int(r.get("draw", 0)) == 0]


def _rate(rows: list[dict], rule: str) -> tuple[float, int]:
    ok = [bool(r["success"]) for r in rows if r["rule"] == rule]
    return (float(np.mean(ok)) if ok else float("nan"), len(ok))


def main(args: Args) -> None:
    rows = ["| setting | b2ff | oracle (C_f) | instances |", "|---|---|---|---|"]
    shas: set[str] = set()  # the online rows' trigger calibrations
    for name, what, flags, labels in settings(args):
        run = args.out / name
        rules = ("b2ff", "oracle") if len(labels) == 2 else ("b2ff",)
        if args.run:
            run_board(
                ["--suites", args.suite, "--split", "test", "--n", str(args.n), "--rules", *rules, *flags],
                run,
                workers=args.workers,
            )
        injected = _rows(run)
        got = [_rate(injected, lab) for lab in labels]
        shas |= {r["trigger_sha"] for r in injected if r["rule"] in labels and r["rule"].endswith("@online")}
        cells = [f"{100 * r:.1f}" if r == r else "-" for r, _ in got] + (["-"] if len(got) == 1 else [])
        rows.append(f"| {what} | {' | '.join(cells)} | {got[0][1]} |")
        if name == f"W{max(args.windows)}":
            rows.append(
                f"| trigger delay 0 steps (controlled, W = {max(args.windows)}) | {' | '.join(cells)} | {got[0][1]} |"
            )
    md = "\n".join(
        [
            f"{args.suite}, {args.n} `test` instances, draw 0 (one draw of a partly chaotic outcome per instance), "
            "shipped selector; success (%) of the injected instances.",
            "",
            *rows,
            *([f"\nOnline rows: trigger calibration {', '.join(sorted(shas))}."] if shas else []),
        ]
    )
    show("protocol_ablations", md, args.publish)


if __name__ == "__main__":
    main(tyro.cli(Args))
