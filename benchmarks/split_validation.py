"""``physics="split"`` validated in expectation against ``exact``, after the recovery entry only.

    b2ff collect-labels --n 40 --draws 4 --physics split --physics-from trigger --out runs/labels/split_val
    b2ff collect-labels --n 70 --draws 2 --physics split --physics-from trigger --out runs/labels/split_val
    b2ff leaderboard --split standard --n 200 --rules no-fix --physics split --qualitative 0 --out runs/nominal_split
    python benchmarks/split_validation.py [--exact benchmarks/data/labels/train_draws] \\
        [--split runs/labels/split_val] [--nominal-split runs/nominal_split] [--publish]

The split arm branches from the *exact* recovery-entry snapshot (``--physics-from trigger``: the prefix, the
injection and the instance pairing are exact's), so the two arms differ only in the physics after it. The
exact arm is the committed label shard (``benchmarks/data/labels/train_draws``). Per (instance, draw) the
whole label vector is compared: ``no-fix`` and each candidate offset of C_f (the oracle's labels).

* **Equivalence** (two one-sided tests): per instance, split minus exact averaged over the draws both
  have; the 90 % percentile bootstrap interval over instances must lie within +-3 points pooled over
  suites, +-6 per suite (reported). For the vector's mean and for each entry.
* **Disagreement**: on the same (instance, draw) split's outcomes disagree with exact's in some share of
  the entries; exact disagrees with itself across draws in some share. The excess (split-vs-exact minus
  exact's draw-to-draw, per instance) must have a 95 % upper bound (one-sided) below 3 points.

* **Nominal success**: with ``--nominal-split``, standard LIBERO (no failure) under split from reset against
  the committed exact standard board, ``no-fix`` on the same init states, within +-3 per suite.

* **Injections** (``--injections EXACT SPLIT``): the applied magnitudes per type and bin, the rejected
  directions and no-fix's success, each mode from reset (its own prefix), paired per instance. In the label
  arms above they are the same by construction (the injection ran exact).
"""

from __future__ import annotations

import argparse
import gzip
import itertools
import json
from collections import defaultdict
from pathlib import Path

import numpy as np
from _publish import show

from b2ff_policy.stats import bootstrap_ci

SUITES = ("Object", "Spatial", "Goal", "Long")
OFFSETS = ("Δ-1", "Δ+0", "Δ+1", "Δ+2", "Δ+4")
ENTRIES = ("no-fix", *OFFSETS)
POOLED_MARGIN, SUITE_MARGIN, EXCESS_MARGIN = 0.03, 0.06, 0.03


def _rows(path: Path) -> list[dict]:
    p = path / "episodes.jsonl"
    if p.exists():
        return [json.loads(x) for x in p.read_text().splitlines() if x.strip()]
    with gzip.open(path / "episodes.jsonl.gz", "rt") as f:
        return [json.loads(x) for x in f if x.strip()]


def label_vectors(rows: list[dict]) -> dict[tuple[str, int], tuple[str, np.ndarray]]:
    """(instance, draw) -> (suite, (6,) bool: no-fix, then the oracle's label per candidate), for the
    contexts where the trigger fired (a full C_f)."""
    nofix = {(r["instance"], r["draw"]): r for r in rows if r["rule"] == "no-fix"}
    out = {}
    for r in rows:
        key = (r["instance"], r["draw"])
        if r["rule"] != "oracle" or key not in nofix or len(r.get("labels") or []) != len(OFFSETS):
            continue
        out[key] = (r["suite"], np.array([bool(nofix[key]["success"]), *map(bool, r["labels"])]))
    return out


def per_instance(exact: dict, split: dict) -> dict[str, dict]:
    """instance -> suite, the draws both arms have, and their (K, 6) outcome arrays."""
    by: dict[str, dict] = defaultdict(lambda: {"draws": [], "exact": [], "split": []})
    for (inst, j), (suite, v) in sorted(split.items()):
        if (inst, j) in exact:
            d = by[inst]
            d["suite"] = suite
            d["draws"].append(j)
            d["split"].append(v)
            d["exact"].append(exact[(inst, j)][1])
    for d in by.values():
        d["split"], d["exact"] = np.array(d["split"]), np.array(d["exact"])
    # exact's own draws of the instance (for its draw-to-draw disagreement), whether split has them or not
    for (inst, _), (_, v) in sorted(exact.items()):
        if inst in by:
            by[inst].setdefault("exact_all", []).append(v)
    return dict(by)


def _tost(values: list[float], margin: float) -> tuple[float, float, float, bool]:
    lo, hi = bootstrap_ci(values, level=0.90)
    return float(np.mean(values)), lo, hi, bool(-margin < lo and hi < margin)


def equivalence(insts: dict, suites: list[str]) -> list[str]:
    lines = [
        "| entry | " + " | ".join([*suites, "all"]) + " |",
        "|---|" + "---|" * (len(suites) + 1),
    ]
    for e, name in [(None, "label vector (mean of 6)"), *enumerate(ENTRIES)]:
        cells = []
        for s in [*suites, "all"]:
            ds = [
                float(np.mean(d["split"] - d["exact"].astype(float)) if e is None else np.mean(
                    d["split"][:, e].astype(float) - d["exact"][:, e]))
                for d in insts.values()
                if s in ("all", d["suite"])
            ]  # fmt: skip
            if not ds:
                cells.append("-")
                continue
            m, lo, hi, ok = _tost(ds, POOLED_MARGIN if s == "all" else SUITE_MARGIN)
            cells.append(f"{100 * m:+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}] {'✓' if ok else '✗'}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return lines


def disagreement(insts: dict, suites: list[str]) -> list[str]:
    lines = [
        "| | " + " | ".join([*suites, "all"]) + " |",
        "|---|" + "---|" * (len(suites) + 1),
    ]
    rows: dict[str, list[str]] = {"split vs exact, same draw": [], "exact vs exact, other draws": [], "excess": []}
    for s in [*suites, "all"]:
        se, ee, ex = [], [], []
        for d in insts.values():
            allx = d.get("exact_all", [])
            if s not in ("all", d["suite"]) or len(allx) < 2:
                continue
            a = float(np.mean(d["split"] != d["exact"]))
            b = float(np.mean([np.mean(x != y) for x, y in itertools.combinations(allx, 2)]))
            se.append(a)
            ee.append(b)
            ex.append(a - b)
        if not ex:
            for k in rows:
                rows[k].append("-")
            continue
        _, hi = bootstrap_ci(ex, level=0.90)  # its upper end: the one-sided 95 % bound
        rows["split vs exact, same draw"].append(f"{100 * np.mean(se):.1f}")
        rows["exact vs exact, other draws"].append(f"{100 * np.mean(ee):.1f}")
        ok = ("✓" if hi < EXCESS_MARGIN else "✗") if s == "all" else ""
        rows["excess"].append(f"{100 * np.mean(ex):+.1f} (95 % upper {100 * hi:+.1f}) {ok}")
    lines += [f"| {k} | " + " | ".join(v) + " |" for k, v in rows.items()]
    return lines


def nominal(exact_rows: list[dict], split_rows: list[dict]) -> list[str]:
    """Standard LIBERO (no failure), ``no-fix`` on the same init states: split minus exact per suite."""
    ex = {r["instance"]: (r["suite"], bool(r["success"])) for r in exact_rows if r["rule"] == "no-fix"}
    sp = {r["instance"]: bool(r["success"]) for r in split_rows if r["rule"] == "no-fix"}
    common = sorted(set(ex) & set(sp))
    lines = ["| suite | episodes | exact | split | split - exact [90 %] |", "|---|---|---|---|---|"]
    for s in [*SUITES, "all"]:
        ids = [i for i in common if s in ("all", ex[i][0])]
        if not ids:
            continue
        d = [float(sp[i]) - float(ex[i][1]) for i in ids]
        m, lo, hi, ok = _tost(d, POOLED_MARGIN)
        lines.append(
            f"| {s} | {len(ids)} | {100 * np.mean([ex[i][1] for i in ids]):.1f} | "
            f"{100 * np.mean([sp[i] for i in ids]):.1f} | {100 * m:+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}] "
            f"{'✓' if ok else '✗'} |"
        )
    return lines


def _applied_value(r: dict) -> float:
    a = r["applied"]
    return float(a["tilt_deg"] if r["type"] == "object_laydown" else a["magnitude_m"] * 100)  # degrees / cm


def _mean_applied(rows: list[dict]) -> float:
    return float(np.mean([_applied_value(r) for r in rows])) if rows else float("nan")


def injections(exact_rows: list[dict], split_rows: list[dict]) -> list[str]:
    """Failure instances run from reset in both modes (``no-fix``): whether the failure was injected, the
    applied magnitude per type and bin (cm; degrees for laydown), the rejected directions, and no-fix's
    success; split minus exact paired per instance (their prefixes differ: each mode's own trajectory)."""
    ex = {r["instance"]: r for r in exact_rows if r["rule"] == "no-fix" and r.get("draw", 0) == 0}
    sp = {r["instance"]: r for r in split_rows if r["rule"] == "no-fix" and r.get("draw", 0) == 0}
    common = sorted(set(ex) & set(sp))
    lines = [
        "| type | bin | instances | injected exact / split | applied exact | applied split | split - exact [90 %] "
        "| rejected directions exact / split |",
        "|---|---|---|---|---|---|---|---|",
    ]
    keys = sorted({(ex[i]["type"], ex[i]["bin"]) for i in common})
    for t, b in keys:
        ids = [i for i in common if (ex[i]["type"], ex[i]["bin"]) == (t, b)]
        both = [i for i in ids if ex[i].get("applied") and sp[i].get("applied")]
        d = [_applied_value(sp[i]) - _applied_value(ex[i]) for i in both]
        lo, hi = bootstrap_ci(d, level=0.90) if d else (float("nan"), float("nan"))
        unit = "°" if t == "object_laydown" else " cm"
        lines.append(
            f"| {t} | {b} | {len(ids)} | {sum(bool(ex[i]['injected']) for i in ids)} / "
            f"{sum(bool(sp[i]['injected']) for i in ids)} | {_mean_applied([ex[i] for i in both]):.2f}{unit} | "
            f"{_mean_applied([sp[i] for i in both]):.2f}{unit} | "
            + (f"{np.mean(d):+.2f} [{lo:+.2f}, {hi:+.2f}] |" if d else "- |")
            + f" {np.mean([ex[i].get('rejected_attempts', 0) for i in both]) if both else 0:.2f} / "
            f"{np.mean([sp[i].get('rejected_attempts', 0) for i in both]) if both else 0:.2f} |"
        )
    rated = [i for i in common if ex[i]["injected"] and sp[i]["injected"]]
    d = [float(sp[i]["success"]) - float(ex[i]["success"]) for i in rated]
    if d:
        m, lo, hi, ok = _tost(d, POOLED_MARGIN)
        se, ss = (100 * np.mean([x[i]["success"] for i in rated]) for x in (ex, sp))
        verdict = "within" if ok else "not within"
        lines += [
            "",
            f"No-fix success from reset on the {len(rated)} instances injected in both: exact {se:.1f}, split "
            f"{ss:.1f}, split - exact {100 * m:+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}] (90 %; {verdict} ±3; each "
            "mode's own trajectory from reset, so a draw-like comparison).",
        ]
    return lines


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--exact", type=Path, default=Path("benchmarks/data/labels/train_draws"))
    p.add_argument("--split", type=Path, default=Path("runs/labels/split_val"))
    p.add_argument("--nominal-exact", type=Path, default=Path("benchmarks/data/boards/table1_standard_strict"))
    p.add_argument("--nominal-split", type=Path, default=None, help="a `--split standard --physics split` board")
    p.add_argument(
        "--injections", type=Path, nargs=2, default=None, metavar=("EXACT", "SPLIT"),
        help="two `b2ff leaderboard --rules no-fix --split train` boards from reset, --physics exact and split",
    )  # fmt: skip
    p.add_argument("--publish", action="store_true")
    args = p.parse_args()
    exact_rows, split_rows = _rows(args.exact), _rows(args.split)
    modes = {(r.get("physics", "exact"), r.get("physics_from", "start")) for r in split_rows}
    if not modes <= {("split", "trigger"), ("exact", "trigger")} or ("split", "trigger") not in modes:
        raise SystemExit(f"{args.split} holds no rows of --physics split --physics-from trigger (has {sorted(modes)})")
    insts = per_instance(label_vectors(exact_rows), label_vectors(split_rows))
    suites = [s for s in SUITES if any(d["suite"] == s for d in insts.values())]
    n = {s: sum(d["suite"] == s for d in insts.values()) for s in suites}
    pairs = sum(len(d["draws"]) for d in insts.values())
    lines = [
        f"Exact: `{args.exact}` ({len(exact_rows)} rows); split: `{args.split}` ({len(split_rows)} rows), branched "
        "from exact recovery entries (`--physics-from trigger`). Contexts where the trigger fired in both: "
        + ", ".join(f"{s} {n[s]}" for s in suites)
        + f"; {pairs} (instance, draw) pairs.",
        "",
        "Split minus exact, points (mean over instances of the per-instance mean over shared draws) with the 90 % "
        f"bootstrap interval; ✓: within ±{100 * POOLED_MARGIN:.0f} pooled / ±{100 * SUITE_MARGIN:.0f} per suite "
        "(two one-sided tests at 5 %):",
        "",
        *equivalence(insts, suites),
        "",
        "Disagreement, % of the 6 label entries per (instance, draw); excess = split-vs-exact minus exact's "
        f"draw-to-draw, per instance; ✓: 95 % upper bound below {100 * EXCESS_MARGIN:.0f} points (pooled):",
        "",
        *disagreement(insts, suites),
    ]
    if args.nominal_split is not None:
        lines += [
            "",
            f"Nominal success (standard LIBERO, `no-fix`, the same init states): exact `{args.nominal_exact}`, "
            f"split `{args.nominal_split}`; ✓: the 90 % paired bootstrap interval within ±{100 * POOLED_MARGIN:.0f}:",
            "",
            *nominal(_rows(args.nominal_exact), _rows(args.nominal_split)),
        ]
    if args.injections is not None:
        lines += [
            "",
            f"Injections from reset (`no-fix`, each mode's own prefix): exact `{args.injections[0]}`, split "
            f"`{args.injections[1]}`; applied magnitude per type and bin, split minus exact paired per instance:",
            "",
            *injections(_rows(args.injections[0]), _rows(args.injections[1])),
        ]
    show("split_validation", "\n".join(lines), args.publish)


if __name__ == "__main__":
    main()
