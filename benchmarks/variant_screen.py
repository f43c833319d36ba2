"""The equal-data screen of issue 39: reference-policy variants against a control trained by today's recipe on
the same data, each judged by its deployable gain (``deployable_gain.py``), side by side and paired.

    python benchmarks/variant_screen.py --control ctl=runs/deployable_gain/obj_ctl \
        --variants task=runs/deployable_gain/obj_task rel=runs/deployable_gain/obj_rel [--publish]

Each ARM=DIR is a finished ``deployable_gain.py --out DIR``. Per arm (pooled and per suite): contexts, no-fix,
G_sel (``b2ff-abstain`` − no-fix) with its 95 % interval, G_const, the LODO ceiling − no-fix. Then each variant
against the control paired by instance (a policy's recovery contexts differ, the instance is the pairing unit;
95 % bootstrap over instances): no-fix, ``b2ff-abstain`` (what a deployment would run) and G_sel.
``--publish`` appends to ``benchmarks/results/variant_screen.md``.
"""

from __future__ import annotations

import argparse
import json
import math
from collections import defaultdict
from pathlib import Path

import numpy as np
from _publish import show

from b2ff_policy import stats


def _load(spec: str) -> tuple[str, dict]:
    name, _, d = spec.partition("=")
    if not d:
        raise SystemExit(f"{spec!r}: give ARM=DIR (a deployable_gain.py --out dir)")
    return name, json.loads((Path(d) / "gain.json").read_text())


def _per_instance(summary: dict) -> dict[tuple[str, str], dict[str, float]]:
    """(suite, instance) -> mean over its contexts of no-fix, b2ff-abstain and their difference."""
    per: dict[tuple[str, str], list[dict]] = defaultdict(list)
    for r in summary["rows"]:
        per[(r["suite"], r["instance"])].append(r)
    return {
        k: {
            "no-fix": float(np.mean([r["no-fix"] for r in rs])),
            "b2ff-abstain": float(np.mean([r["b2ff-abstain"] for r in rs])),
            "G_sel": float(np.mean([r["b2ff-abstain"] - r["no-fix"] for r in rs])),
        }
        for k, rs in per.items()
    }


def _ci(v: list[float]) -> str:
    if not v:
        return "-"
    lo, hi = stats.bootstrap_ci(v, resamples=10_000)
    return f"{100 * np.mean(v):+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}]"


def _g(d: dict | None) -> str:
    if not d or math.isnan(d["mean"]):
        return "-"
    return f"{100 * d['mean']:+.1f} [{100 * d['lo']:+.1f}, {100 * d['hi']:+.1f}]"


def _best_offset(rows: list[dict], suite: str) -> str:
    """The fixed offset with the highest mean (offset − no-fix) over the suite's contexts ("all": every one)."""
    rs = [r for r in rows if suite == "all" or r["suite"] == suite]
    if not rs:
        return "-"
    means = {d: float(np.mean([r["offsets"][d] - r["no-fix"] for r in rs])) for d in rs[0]["offsets"]}
    d = max(means, key=means.get)
    return f"Δ{int(d):+d}: {100 * means[d]:+.1f}"


def report(
    control: tuple[str, dict], variants: list[tuple[str, dict]], baseline: tuple[str, dict] | None = None
) -> str:
    arms = [control, *variants]
    lines = [
        "| arm | suite | contexts | no-fix | b2ff-abstain | G_sel | abstained | G_b2ff | best Δ − no-fix | G_const "
        "| LODO − no-fix |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, sm in arms:
        for suite, s in sm["summary"].items():
            lines.append(
                f"| {name} | {suite} | {s['contexts']} | {100 * s['no-fix']:.1f} | {100 * s['b2ff-abstain']:.1f} | "
                f"{_g(s['G_b2ff-abstain'])} | {100 * s['abstained']:.0f}% | {_g(s.get('G_b2ff'))} | "
                f"{_best_offset(sm['rows'], suite)} | {_g(s['G_const'])} | {_g(s['G_lodo'])} |"
            )
    base = _per_instance(control[1])
    lines += [
        "",
        f"Paired by instance against `{control[0]}` (instances injected for both; 95 % bootstrap over instances):",
        "",
        "| variant | instances | no-fix | b2ff-abstain | G_sel |",
        "|---|---|---|---|---|",
    ]
    for name, sm in variants:
        mine = _per_instance(sm)
        both = sorted(base.keys() & mine.keys())
        cols = [_ci([mine[k][m] - base[k][m] for k in both]) for m in ("no-fix", "b2ff-abstain", "G_sel")]
        lines.append(f"| {name} − {control[0]} | {len(both)} | " + " | ".join(cols) + " |")
    if baseline is not None:  # what a deployment of each arm gets against the policy it would replace
        ref = _per_instance(baseline[1])
        lines += [
            "",
            f"Each arm's `b2ff-abstain` and no-fix minus `{baseline[0]}`'s no-fix, paired by instance (instances "
            "injected for both; each side's mean over its contexts; 95 % bootstrap over instances):",
            "",
            f"| arm | instances | no-fix − {baseline[0]} no-fix | b2ff-abstain − {baseline[0]} no-fix |",
            "|---|---|---|---|",
        ]
        for name, sm in arms:
            mine = _per_instance(sm)
            both = sorted(ref.keys() & mine.keys())
            cols = [_ci([mine[k][m] - ref[k]["no-fix"] for k in both]) for m in ("no-fix", "b2ff-abstain")]
            lines.append(f"| {name} | {len(both)} | " + " | ".join(cols) + " |")
    return "\n".join(lines) + "\n"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--control", required=True, help="ARM=DIR of the control's deployable_gain run")
    p.add_argument("--variants", nargs="+", required=True, help="ARM=DIR of each variant's run")
    p.add_argument("--baseline", help="ARM=DIR of the shipped policy's run: each arm against its no-fix")
    p.add_argument("--note", default="", help="a paragraph put above the tables (what the arms are, how made)")
    p.add_argument("--publish", action="store_true")
    args = p.parse_args()
    base = _load(args.baseline) if args.baseline else None
    text = report(_load(args.control), [_load(v) for v in args.variants], base)
    show("variant_screen", (args.note.strip() + "\n\n" if args.note else "") + text, args.publish)


if __name__ == "__main__":
    main()
