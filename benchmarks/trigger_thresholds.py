"""The online trigger's threshold setting, chosen without test instances or standard init states (issue
"The online trigger": the threshold lever). Per suite and setting (quantile q of the calibration's
out-of-fold per-trajectory maxima, times margin m; App. B.2 "Calibration and Runtime Protocol"):

- *held-out false*: the share of calibration trajectories (successful nominal rollouts on sampled
  placements) on which the suite's OR set fires at thresholds set from the other half
  (``calibration.heldout_false_share``): the nominal false-trigger estimate;
- *train detected / before inj.*: on injected ``train`` instances, the share whose first crossing comes at
  or after the injection's chunk, and before it (the window spent), read offline from the logged values
  of one board run (``--train-run``, or run here):

      b2ff leaderboard --split train --n N --rules no-fix --trigger online --out <out>/train

The rule, fixed before any result: per suite, of the settings whose held-out false share is at most
``--budget``, the one with the most train detections (ties: the strictest); where none is within budget,
the one with the fewest held-out false triggers (ties: most detections, then the strictest), marked so in
the table. ``--write DIR`` writes that
calibration (models unchanged, thresholds from the stored maxima; ``calibration.rethreshold``), to pass as
``--trigger-calibration DIR`` to the boards, e.g. ``benchmarks/table1.py --calibration DIR``.

    python benchmarks/trigger_thresholds.py --n 24 [--no-run --train-run DIR] [--write DIR] [--publish]
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import tyro
from _board_run import run_board  # benchmarks/_board_run.py
from _publish import show  # benchmarks/_publish.py
from trigger_detector import _rows  # benchmarks/trigger_detector.py: a board's no-fix@online rows


@dataclasses.dataclass(frozen=True)
class Args:
    suites: tuple[str, ...] = ("Object", "Spatial", "Goal", "Long")
    n: int = 24  # train instances per suite (balanced over failure types)
    policy: str = "reference"
    calibration: str | None = None  # the b2ff calibrate-trigger dir to re-threshold (default: the shipped one)
    quantiles: tuple[float, ...] = (1.0, 0.98, 0.95, 0.9)
    margins: tuple[float, ...] = (1.0, 1.25, 1.5, 2.0, 2.5, 3.0)
    budget: float = 0.05  # the most held-out nominal false triggers a chosen setting may have
    workers: int = 2
    out: Path = Path("runs/trigger_thresholds")
    train_run: Path | None = None  # reuse this board dir (else <out>/train)
    run: bool = True  # --no-run: no board; with no --train-run, the held-out false shares only
    write: Path | None = None  # write the chosen calibration here
    publish: bool = False


def train_detection(rows: list[dict], enabled: tuple[str, ...], thresholds: dict[str, float]) -> dict[str, float]:
    """The OR set's detection (at or after the injection's chunk) and early triggers over injected rows."""
    from b2ff_policy.online.detector import OR, outcome, score_series

    at = [outcome(score_series(r, OR, enabled, thresholds), 1.0, r.get("recovery_entry")) for r in rows]
    n = max(1, len(at))
    return {"detected": sum(o["detected"] for o in at) / n, "early": sum(o["early"] for o in at) / n}


def choose(cells: list[dict], budget: float) -> tuple[dict | None, bool]:
    """Of the settings within the false-trigger budget, the most train detections; ties: the strictest
    (highest quantile, then margin). Where none is within budget, the fewest held-out false triggers (ties:
    most detections, then the strictest). Returns (setting, within budget); (None, False) with no train run."""
    rated = [c for c in cells if c.get("detected") is not None]
    ok = [c for c in rated if c["heldout_false"] <= budget]
    if ok:
        return max(ok, key=lambda c: (c["detected"], c["quantile"], c["margin"])), True
    if rated:
        return max(rated, key=lambda c: (-c["heldout_false"], c["detected"], c["quantile"], c["margin"])), False
    return None, False


def main(args: Args) -> None:
    from b2ff_gym.suites import get_suite
    from b2ff_policy.online.calibration import (
        SHIPPED,
        calibration_sha,
        heldout_false_share,
        load,
        rethreshold,
        thresholds_from_maxima,
    )

    suites = [get_suite(s).name for s in args.suites]
    where = Path(args.calibration) if args.calibration else SHIPPED
    train = args.train_run or (args.out / "train" if args.run else None)
    if args.run and args.train_run is None:
        flags = ["--split", "train", "--n", str(args.n), "--suites", *suites, "--policy", args.policy]
        run_board([*flags, "--rules", "no-fix", "--trigger", "online"], train, workers=args.workers,
                  calibration=args.calibration)  # fmt: skip
    head = ["suite", "quantile", "margin", "held-out false", "train detected", "train before inj."]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    result: dict = {}
    chosen: dict[str, tuple[float, float]] = {}
    for s in suites:
        cal = load(where, s)
        mx = cal.meta["out_of_fold_max"]
        rows = _rows(train, s, injected=True) if train is not None else []
        cells = []
        for q in args.quantiles:
            for m in args.margins:
                th = thresholds_from_maxima(mx, q, m)
                c = {"quantile": q, "margin": m, "heldout_false": heldout_false_share(mx, cal.enabled, q, m)}
                c |= train_detection(rows, cal.enabled, th) if rows else {"detected": None, "early": None}
                cells.append(c)
        best, in_budget = choose(cells, args.budget)
        result[s] = {"enabled": cal.enabled, "train_rows": len(rows), "cells": cells, "chosen": best,
                     "within_budget": in_budget}  # fmt: skip
        if best is not None:
            chosen[s] = (best["quantile"], best["margin"])
        for c in cells:
            mark = "**" if c is best else ""
            det = "-" if c["detected"] is None else f"{100 * c['detected']:.1f}"
            early = "-" if c["early"] is None else f"{100 * c['early']:.1f}"
            cells_md = [s, f"{c['quantile']:g}", f"{c['margin']:g}", f"{100 * c['heldout_false']:.1f}", det, early]
            lines.append("| " + " | ".join(f"{mark}{x}{mark}" for x in cells_md) + " |")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "trigger_thresholds.json").write_text(json.dumps(result, indent=1) + "\n")
    n_rows = ", ".join(f"{s} {result[s]['train_rows']}" for s in suites)
    over = [s for s in chosen if not result[s]["within_budget"]]  # the fewest held-out false triggers chosen
    fallback = f" (none within budget in {', '.join(over)}: the fewest held-out false triggers)" if over else ""
    pick = ("; ".join(f"{s} q={q:g} m={m:g}" for s, (q, m) in chosen.items()) or "none (no train run)") + fallback
    md = [
        f"Calibration {where.name} ({calibration_sha(where)}), policy `{args.policy}`; injected train rows "
        f"(no-fix continuation, draw 0): {n_rows}; budget {100 * args.budget:g} % held-out false triggers.",
        "",
        *lines,
        "",
        f"Chosen (bold): {pick}. *held-out false*: calibration trajectories on which the suite's OR set fires "
        "at thresholds set from the other half (a nominal false-trigger estimate on sampled placements); "
        "*train detected*: first crossing at or after the injection's chunk; *before inj.*: the window spent "
        "before the failure.",
    ]
    if args.write is not None and chosen:
        why = f"benchmarks/trigger_thresholds.py: held-out false <= {args.budget:g}, most train detections{fallback}"
        out = rethreshold(where, args.write, chosen, why)
        md.append(f"\nWritten: `{out}` ({calibration_sha(out)}).")
    show("trigger_thresholds", "\n".join(md), args.publish)


if __name__ == "__main__":
    main(tyro.cli(Args))
