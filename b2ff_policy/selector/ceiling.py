"""The learnable ceiling of a label set (``b2ff collect-labels --draws K``): per suite, how much of the
candidate oracle's headroom over ``no-fix`` is real in expectation, and how much is luck.

Per context a ``(K, O)`` outcome table (``b2ff_policy.stats``): the K draws of each candidate of C_f,
and of ``no-fix`` as one more option. Labels collected with ``--draw-from start`` hold one context per
(instance, draw); their tables stack the K neighbouring contexts of one source instance as the rows,
so the leave-one-out ceiling then measures how well the best candidate of neighbouring contexts
transfers to a context nearby: what a learned selector has to generalise over.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from b2ff_gym.suites import SUITES
from b2ff_policy import stats
from b2ff_policy.oracle_data import load_oracle_dataset

OFFSETS = (-1, 0, 1, 2, 4)  # Delta of paper Sec. 4.1: the fixed rules' candidates


def context_tables(samples: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """One entry per context (or, for per-draw contexts, per source instance): suite, instance,
    ``cand`` (K, C) candidate outcomes, ``no_fix`` (K,) or None, ``offsets`` (C,)."""
    whole: list[dict[str, Any]] = []
    parts: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for s in samples:
        if len(s["labels"]) == 0:
            continue
        a = s["attrs"]
        entry = {
            "suite": str(a["suite"]),
            "instance": str(a.get("source_instance", a["instance"])),
            "cand": np.asarray(s["draw_labels"], bool),
            "no_fix": None if s.get("no_fix_draws") is None else np.asarray(s["no_fix_draws"], bool),
            "offsets": np.asarray(s["candidate_offsets"], np.int64),
        }
        if int(a.get("draw", -1)) >= 0:  # a context of its own (noise from the start): stack by source
            parts[(entry["suite"], entry["instance"])].append({**entry, "draw": int(a["draw"])})
        else:
            whole.append(entry)
    for (suite, inst), es in sorted(parts.items()):
        es = sorted(es, key=lambda e: e["draw"])
        if len({tuple(e["offsets"]) for e in es}) != 1:
            continue  # neighbouring contexts with other candidates (the bank's edge moved): not comparable
        nf = None if any(e["no_fix"] is None for e in es) else np.concatenate([e["no_fix"] for e in es])
        whole.append(
            {
                "suite": suite,
                "instance": inst,
                "cand": np.concatenate([e["cand"] for e in es]),
                "no_fix": nf,
                "offsets": es[0]["offsets"],
            }
        )
    return whole


def suite_ceilings(tables: Sequence[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per suite (and ``all``: contexts pooled): contexts, K, no-fix and each offset's success over
    draws, both oracles and both ceiling estimates over C_f and over C_f ∪ {no-fix}, outcome flips.
    Where some contexts have K >= 2 draws, those with one draw (a run in progress) are left out."""
    by: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for t in tables:
        by[t["suite"]].append(t)
    out = {}
    order = {name: i for i, name in enumerate(SUITES)}  # the benchmark's suite order, then any other
    for suite, ts in [*sorted(by.items(), key=lambda kv: (order.get(kv[0], len(order)), kv[0])), ("all", list(tables))]:
        if any(len(t["cand"]) >= 2 for t in ts):  # contexts of one draw (a run in progress) estimate nothing
            ts = [t for t in ts if len(t["cand"]) >= 2]
        if not ts:
            continue
        with_nf = [t for t in ts if t["no_fix"] is not None]
        cand = [t["cand"] for t in ts]
        union = [stats.with_column(t["cand"], t["no_fix"]) for t in with_nf]
        row: dict[str, Any] = {
            "contexts": len(ts),
            "draws": min(len(c) for c in cand),
            "max_draws": max(len(c) for c in cand),
            "no_fix": float(np.mean([t["no_fix"].mean() for t in with_nf])) if with_nf else math.nan,
            "offsets": {
                int(o): float(np.mean(v))
                if (v := [t["cand"][:, list(t["offsets"]).index(o)].mean() for t in ts if o in t["offsets"]])
                else math.nan
                for o in OFFSETS
            },
            "C_f": stats.ceiling_summary(cand),
            "C_f+no-fix": stats.ceiling_summary(union) if union else None,
        }
        out[suite] = row
    return out


def ceiling_markdown(result: dict[str, dict[str, Any]], *, title: str = "") -> str:
    """The per-suite ceiling table (percent), as ``benchmarks/selector_report.py`` prints it."""
    p = lambda x: "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.1f}"  # noqa: E731
    lines = [title, ""] if title else []
    lines += [
        "| suite | contexts | K | flips | no-fix | "
        + " | ".join(f"Δ={o:+d}" for o in OFFSETS)
        + " | oracle (C_f) draw 0 / over draws | ceiling (C_f) LODO / plug-in "
        "| oracle (C_f ∪ no-fix) draw 0 / over draws | ceiling (C_f ∪ no-fix) LODO / plug-in |",
        "|" + "---|" * (9 + len(OFFSETS)),
    ]
    for suite, r in result.items():
        a, b = r["C_f"], r["C_f+no-fix"] or {}
        k = r["draws"] if r["draws"] == r.get("max_draws", r["draws"]) else f"{r['draws']}–{r['max_draws']}"
        lines.append(
            f"| {suite} | {r['contexts']} | {k} | {p(b.get('flip_share', a['flip_share']))} | "
            f"{p(r['no_fix'])} | "
            + " | ".join(p(r["offsets"][o]) for o in OFFSETS)
            + f" | {p(a['oracle_draw0'])} / {p(a['oracle_over_draws'])} | {p(a['ceiling_lodo'])} / "
            f"{p(a['ceiling_plug_in'])} | {p(b.get('oracle_draw0'))} / {p(b.get('oracle_over_draws'))} | "
            f"{p(b.get('ceiling_lodo'))} / {p(b.get('ceiling_plug_in'))} |"
        )
    return "\n".join(lines) + "\n"


def label_ceiling(paths: Sequence[str | Path]) -> dict[str, dict[str, Any]]:
    """``suite_ceilings`` of the ``oracle_*.hdf5`` label files ``paths``."""
    samples = [s for p in paths for s in load_oracle_dataset(p)]
    return suite_ceilings(context_tables(samples))
