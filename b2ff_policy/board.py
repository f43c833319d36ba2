"""The board's tables from finished rows: success per rule, suite and failure type, paired tests against
``no-fix``, the oracles and, over noise draws, the learnable ceiling; written as md, csv, json and PNG.

Draw 0 (the run without noise) keeps the paper's statistics: Wilson intervals and an exact McNemar test
on the paired instances. With ``--draws K`` (``b2ff_policy.draws``) each instance's success is the mean
of its K draws, and the board adds: a bootstrap interval over instances (draws stay with their
instance), a Monte-Carlo sign-flip test of the per-instance mean difference against ``no-fix`` (10^5
flips, fixed seed) with a paired bootstrap interval of that difference, and, where the oracle ran in
every draw, both estimates of the learnable ceiling and the share of outcomes that flip between draws
(``b2ff_policy.stats``).

Two oracles, neither deployable: ``oracle (C_f)`` (the registered ``oracle`` rule, paper App. F: the
best candidate of C_f in hindsight) bounds the rules that hold a bank candidate, not ``no-fix``, which
may beat it; ``oracle (C_f ∪ no-fix)`` also counts the nominal continuation, so it bounds every rule
here.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from b2ff_gym.instances import NO_FAILURE
from b2ff_policy import stats
from b2ff_policy.draws import SEED_DRAWS
from b2ff_policy.provenance import LEADERBOARD_SCHEMA, schema_comment
from b2ff_policy.rules import is_deployable
from b2ff_policy.triggers import parse_rule_label

TYPES = ("gripper_xy", "object_xy", "object_laydown")
TYPE_SHORT = {"gripper_xy": "Grip.", "object_xy": "Obj.", "object_laydown": "Lay."}
ORACLE, NO_FIX = "oracle", "no-fix"
ORACLE_NO_FIX = "oracle+no-fix"  # derived from the oracle's and no-fix's rows, not a registered rule
SHOWN = {ORACLE: "oracle (C_f)", ORACLE_NO_FIX: "oracle (C_f ∪ no-fix)"}
MEANING = {
    ORACLE: "the best candidate of C_f in hindsight (paper App. F); bounds the rules that hold a candidate",
    ORACLE_NO_FIX: "the best of C_f and the nominal continuation in hindsight; bounds every rule here",
}
FLIPS = 100_000  # sign flips of the paired test
RESAMPLES = 10_000  # bootstrap resamples


def _deployable(rule: str) -> bool:
    return rule not in SHOWN and is_deployable(parse_rule_label(rule)[0])


def shown(rule: str) -> str:
    """A rule's name in the tables (the oracles named for what they bound)."""
    return SHOWN.get(rule, rule)


def _cell(k: int, n: int) -> dict[str, Any]:
    lo, hi = stats.wilson(k, n)
    return {"k": k, "n": n, "rate": k / n if n else math.nan, "lo": lo, "hi": hi}


def _successes(rows: list[dict | None]) -> list[bool]:
    return [bool(x["success"]) for x in rows if x is not None]


def _oracle_no_fix(o: dict | None, nf: dict | None) -> dict | None:
    """The derived row of ``oracle (C_f ∪ no-fix)`` in one draw (None when either row is missing)."""
    if o is None or nf is None:
        return None
    return {**o, "rule": ORACLE_NO_FIX, "success": bool(o["success"]) or bool(nf["success"])}


def _table(orows: list[dict | None], nrows: list[dict | None], with_no_fix: bool) -> np.ndarray | None:
    """One instance's (K, O) outcome table over the draws where the oracle (and no-fix) rows exist: the
    per-candidate labels, or the episode's success where the trigger never fired (one option)."""
    out = []
    for o, nf in zip(orows, nrows, strict=True):
        if o is None or (with_no_fix and nf is None):
            continue
        opts = [bool(x) for x in o.get("labels") or []] or [bool(o["success"])]
        out.append(opts + ([bool(nf["success"])] if with_no_fix else []))
    if not out or len({len(x) for x in out}) != 1:
        return None
    return np.asarray(out, bool)


def report(
    cfg: Any,
    suites: list[str],
    labels: dict[str, str],
    insts: dict[str, list[dict]],
    rules: tuple[str, ...],
    done: dict,
    *,
    wall_seconds: float = 0.0,
    ran_instances: int = 0,
    notes: list[str] | None = None,
) -> dict[str, Any]:
    """Tables from the finished rows of the selected instances (``cfg``: a ``LeaderboardConfig``): md,
    csv, json and the PNG in ``cfg.out``; returns the JSON summary.

    An instance with a row whose failure was not injected (``injected`` false: the episode ended before
    the failure step, or no valid perturbation existed) tests no recovery: it is listed under
    ``uninjected`` and left out of every rate and pair of its suite. A standard instance (no failure
    asked for: ``--split standard``) is always rated."""
    seed, n_draws = cfg.eval.seed, max(1, int(cfg.eval.draws))
    derived = ORACLE in rules and NO_FIX in rules
    table_rules = (*rules, ORACLE_NO_FIX) if derived else tuple(rules)
    cells: dict[str, dict[str, dict[str, Any]]] = defaultdict(dict)  # rule -> "suite/type" -> cell (draw 0)
    tests: dict[str, dict[str, dict[str, Any]]] = defaultdict(dict)  # rule -> suite -> mcnemar (draw 0)
    over: dict[str, dict[str, dict[str, Any]]] = defaultdict(dict)  # rule -> suite -> over draws
    paired: dict[str, dict[str, dict[str, Any]]] = defaultdict(dict)  # rule -> suite -> sign-flip vs no-fix
    ceilings: dict[str, dict[str, Any]] = {}  # suite -> {"C_f": ..., "C_f+no-fix": ...}
    missing = 0
    steps = {"executed": 0, "independent": 0}
    spent = {"seconds": 0.0, "policy_seconds": 0.0}  # rows' time, and of it the policy's calls
    uninjected: dict[str, list[str]] = {}
    branching: dict[str, list[str]] = {}
    for s in suites:
        lab = labels[s]
        ids = [i["id"] for i in insts[s]]
        rows = {(i, r, j): done.get((lab, i, r, seed, j)) for i in ids for r in rules for j in range(n_draws)}
        if derived:
            for i in ids:
                for j in range(n_draws):
                    rows[(i, ORACLE_NO_FIX, j)] = _oracle_no_fix(rows[(i, ORACLE, j)], rows[(i, NO_FIX, j)])
        missing += sum(rows[(i, r, 0)] is None for i in ids for r in rules)
        uninjected[s] = [
            i
            for i in ids
            if any(
                rows[(i, r, 0)] and not rows[(i, r, 0)]["injected"] and rows[(i, r, 0)]["type"] != NO_FAILURE
                for r in rules
            )
        ]
        branching[s] = sorted({x.get("branching") or "" for x in rows.values() if x is not None} - {""})
        for (_, r, _), x in rows.items():  # the steps a run executed count whether or not the instance is rated
            if x is not None and r != ORACLE_NO_FIX:
                spent["seconds"] += float(x.get("seconds") or 0.0)
                spent["policy_seconds"] += float(x.get("policy_seconds") or 0.0)
                steps["executed"] += int(x.get("new_sim_steps", x["sim_steps"]))
                steps["independent"] += (
                    # a rule run offline (the oracle) ran every candidate
                    sum(x.get("candidate_sim_steps") or []) if not _deployable(x["rule"]) else int(x["sim_steps"])
                )
        rated = [i for i in ids if i not in set(uninjected[s])]
        means = {r: _instance_means(rows, rated, r, n_draws) for r in table_rules}
        for r in table_rules:
            first = [rows[(i, r, 0)] for i in rated if rows[(i, r, 0)] is not None]
            cells[r][f"{s}/all"] = _cell(sum(_successes(first)), len(first))
            for t in TYPES:
                sub = [x for x in first if x["type"] == t]
                cells[r][f"{s}/{t}"] = _cell(sum(_successes(sub)), len(sub))
            vals = list(means[r].values())
            lo, hi = stats.bootstrap_ci(vals, resamples=RESAMPLES, seed=0)
            k = [len(_successes([rows[(i, r, j)] for j in range(n_draws)])) for i in means[r]]
            over[r][s] = {
                "n": len(vals),
                "rate": float(np.mean(vals)) if vals else math.nan,
                "lo": lo,
                "hi": hi,
                "draws": min(k) if k else 0,  # draws per instance (the fewest)
            }
            if r != NO_FIX and NO_FIX in rules:
                tests[r][s] = _mcnemar(rows, rated, r)
                both = [i for i in means[r] if i in means[NO_FIX]]
                d = [means[r][i] - means[NO_FIX][i] for i in both]
                dlo, dhi = stats.bootstrap_ci(d, resamples=RESAMPLES, seed=0)
                paired[r][s] = {
                    "pairs": len(d),
                    "diff": float(np.mean(d)) if d else math.nan,
                    "lo": dlo,
                    "hi": dhi,
                    "p": stats.sign_flip_test(d, flips=FLIPS, seed=0),
                }
        seeded = any(x is not None and x.get("draw_noise") == SEED_DRAWS for x in rows.values())
        if ORACLE in rules and not seeded:  # seed draws move the context: no ceiling
            ceilings[s] = _ceilings(rows, rated, n_draws, with_no_fix=NO_FIX in rules)
        elif seeded:
            notes = [*(notes or []), f"{s}: draws from the policy's seeds ({SEED_DRAWS}): contexts move, no ceiling"]
    for r in table_rules:
        rates = [cells[r][f"{s}/all"]["rate"] for s in suites]
        cells[r]["avg"] = {"rate": float(np.mean(rates)) if rates else math.nan}
        o = [over[r][s]["rate"] for s in suites]
        over[r]["avg"] = {"rate": float(np.mean(o)) if o else math.nan}
    saved = 1 - steps["executed"] / steps["independent"] if steps["independent"] else 0.0
    machines = sorted({json.dumps(r["machine"], sort_keys=True) for r in done.values() if r.get("machine")})
    summary = {
        "schema": LEADERBOARD_SCHEMA,
        "config": {k: str(v) if isinstance(v, Path) else v for k, v in dataclasses.asdict(cfg).items()},
        "rules": list(rules),
        "table_rules": list(table_rules),
        "suites": suites,
        "policies": labels,
        "policy_fingerprints": _fingerprints(done, labels, insts, suites),
        "instances": {s: len(insts[s]) for s in suites},
        "rated_instances": {s: len(insts[s]) - len(uninjected[s]) for s in suites},
        "uninjected": uninjected,
        "branching": branching,
        "missing_rows": missing,
        "draws": n_draws,
        "draw_noise": {"sigma": cfg.eval.draw_sigma, "from": cfg.eval.draw_from},
        "machines": [json.loads(m) for m in machines],
        "cells": cells,
        "mcnemar_vs_no_fix": tests,
        "over_draws": over,
        "paired_vs_no_fix": paired,
        "ceilings": ceilings,
        "sim_steps": {**steps, "saved_fraction": saved},
        "wall_seconds": round(wall_seconds, 1),
        # of the rows' time, inside the policy's calls (remote: round trips included); the rest is simulation
        "time": {k: round(v, 1) for k, v in spent.items()},
        "ran_instances": ran_instances,
        "notes": list(notes or []),
    }
    write(cfg.out, summary, title=f"`{cfg.split}` split, seed {seed}")
    return summary


def write(out: Path, summary: dict[str, Any], *, title: str) -> None:
    """``leaderboard.json`` / ``.csv`` / ``.md`` and ``success_by_type.png`` of a summary into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    summary["title"] = title
    (out / "leaderboard.json").write_text(json.dumps(summary, indent=1, default=str) + "\n")
    _write_csv(out, summary)
    write_markdown(out, summary)
    _plot(out, summary)


def _instance_means(rows: dict, rated: list[str], rule: str, n_draws: int) -> dict[str, float]:
    """Per rated instance, ``rule``'s success averaged over the draws it has."""
    out = {}
    for i in rated:
        ok = _successes([rows[(i, rule, j)] for j in range(n_draws)])
        if ok:
            out[i] = float(np.mean(ok))
    return out


def _mcnemar(rows: dict, rated: list[str], rule: str) -> dict[str, Any]:
    pairs = [(rows[(i, rule, 0)], rows[(i, NO_FIX, 0)]) for i in rated]
    pairs = [(a["success"], b["success"]) for a, b in pairs if a is not None and b is not None]
    b = sum(bool(a) and not c for a, c in pairs)
    c = sum(bool(c) and not a for a, c in pairs)
    return {"rule_only": b, "no_fix_only": c, "p": stats.mcnemar_exact(b, c), "pairs": len(pairs)}


def _ceilings(rows: dict, rated: list[str], n_draws: int, with_no_fix: bool) -> dict[str, Any]:
    """Oracles and the learnable ceiling over C_f (and C_f ∪ no-fix) from the oracle's per-draw labels."""
    out = {}
    for name, nf in (("C_f", False), ("C_f+no-fix", True)):
        if nf and not with_no_fix:
            continue
        tables = []
        for i in rated:
            t = _table(
                [rows[(i, ORACLE, j)] for j in range(n_draws)],
                [rows.get((i, NO_FIX, j)) for j in range(n_draws)],
                nf,
            )
            if t is not None:
                tables.append(t)
        out[name] = stats.ceiling_summary(tables)
        out[name]["draws"] = min((len(t) for t in tables), default=0)
    return out


def _fingerprints(done: dict, labels: dict[str, str], insts: dict[str, list[dict]], suites: list[str]) -> dict:
    """The policy fingerprint sha per suite, as its rows carry it (None: no rows yet)."""
    out: dict[str, str | None] = {}
    for s in suites:
        out[s] = ", ".join(sorted(shas(done, labels[s], {i["id"] for i in insts[s]}))) or None
    return out


def shas(done: dict, label: str, ids: set[str]) -> set[str]:
    """The policy fingerprints that rows of policy ``label`` on instances ``ids`` carry."""
    return {r.get("policy_sha") for k, r in done.items() if k[0] == label and k[1] in ids} - {None}


def _pct(c: dict[str, Any], ci: bool = False) -> str:
    if not c.get("n") and "k" in c:
        return "-"
    if c.get("rate") is None or math.isnan(c["rate"]):
        return "-"
    s = f"{100 * c['rate']:.1f}"
    return s + (f" [{100 * c['lo']:.0f}–{100 * c['hi']:.0f}]" if ci else "")


def _signed(c: dict[str, Any]) -> str:
    if not c or math.isnan(c.get("diff", math.nan)):
        return "-"
    return f"{100 * c['diff']:+.1f} [{100 * c['lo']:+.0f}, {100 * c['hi']:+.0f}] p={c['p']:.3g}"


def write_markdown(out: Path, sm: dict[str, Any]) -> None:
    """``leaderboard.md``: the draw-0 table, the board over draws and the ceiling, per failure type."""
    suites, rules, cells = sm["suites"], sm.get("table_rules", sm["rules"]), sm["cells"]
    k = int(sm.get("draws", 1))
    lines = [
        schema_comment(LEADERBOARD_SCHEMA),
        f"# B2FF leaderboard — {sm.get('title', '')}",
        "",
        "Success (%) per suite and failure type (Grip. = gripper XY offset, Obj. = object XY shift, Lay. = object",
        "laydown) on draw 0 (the run without noise); *All* with its Wilson 95% interval. *p*: exact McNemar test",
        "against `no-fix` on the paired instances (draw 0). One draw of a partly chaotic outcome per instance"
        + (": see the board over draws below." if k > 1 else " (run `--draws K` to average over noise draws)."),
        "",
    ]
    lines += [f"- **{shown(r)}**: {MEANING[r]} (not deployable)." for r in (ORACLE, ORACLE_NO_FIX) if r in cells]
    lines += [
        "",
        "Instances: "
        + ", ".join(f"{s} {sm['instances'][s]}" for s in suites)
        + ". Policies: "
        + ", ".join(f"{s} `{sm['policies'][s]}` ({(sm['policy_fingerprints'].get(s) or '?')})" for s in suites)
        + ".",
    ]
    if sm.get("machines"):
        lines.append(
            "Rows made on: "
            + "; ".join(f"{m.get('cpu')} ({m.get('simd')})" for m in sm["machines"])
            + " (rows repeat bit for bit on one machine, not across machines: compare boards over draws)."
        )
    lines.append("")
    lines += [f"- {x}" for x in sm.get("notes", [])]
    for s in suites:
        un = sm["uninjected"][s]
        if un:
            lines.append(
                f"- {s}: {len(un)} instance(s) not injected under this policy (the episode ended before the "
                f"failure step, or no valid perturbation), left out of the rates and pairs "
                f"({sm['rated_instances'][s]} rated): {', '.join(f'`{i}`' for i in un)}"
            )
        if any(b.startswith("unbranched") for b in sm["branching"].get(s, [])):
            lines.append(f"- {s}: {'; '.join(sm['branching'][s])}.")
    if lines[-1] != "":
        lines.append("")
    lines += ["| rule | " + " | ".join(suites) + " | Avg |", "|" + "---|" * (len(suites) + 2)]
    for r in rules:  # the compact table: All with its interval per suite, and the average
        name = r if _deployable(r) else f"**{shown(r)}**"
        cols = [_pct(cells[r][f"{s}/all"], ci=True) for s in suites]
        lines.append(f"| {name} | " + " | ".join(cols) + f" | {100 * cells[r]['avg']['rate']:.1f} |")
    if k > 1:
        lines += _draws_section(sm, rules, k)
    lines += ["", "Per failure type (draw 0), with McNemar against `no-fix` (+rule only / −no-fix only):", ""]
    head = ["rule"]
    for s in suites:
        head += [f"{s} All", *(f"{s} {TYPE_SHORT[t]}" for t in TYPES), f"{s} p"]
    head.append("Avg")
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rules:
        row = [r if _deployable(r) else f"**{shown(r)}**"]
        for s in suites:
            row.append(_pct(cells[r][f"{s}/all"], ci=True))
            row += [_pct(cells[r][f"{s}/{t}"]) for t in TYPES]
            t = sm["mcnemar_vs_no_fix"].get(r, {}).get(s)
            row.append(f"{t['p']:.3f} (+{t['rule_only']}/−{t['no_fix_only']})" if t else "")
        row.append(f"{100 * cells[r]['avg']['rate']:.1f}")
        lines.append("| " + " | ".join(row) + " |")
    st = sm["sim_steps"]
    lines += [
        "",
        f"Shared-prefix branching: {st['executed']:,} sim steps executed for episodes that would take "
        f"{st['independent']:,} run independently ({100 * st['saved_fraction']:.1f}% saved). "
        f"Wall time of this run: {sm['wall_seconds']} s for {sm['ran_instances']} instances not already done.",
    ]
    tm = sm.get("time") or {}
    if tm.get("seconds"):
        lines[-1] += (
            f" The rows' episodes took {tm['seconds']:,.0f} s, {tm['policy_seconds']:,.0f} s of it "
            f"({100 * tm['policy_seconds'] / tm['seconds']:.0f}%) in policy calls and the rest in simulation."
        )
    if sm["missing_rows"]:
        lines.append(f"\n**{sm['missing_rows']} (instance, rule) results are missing** (a failed or interrupted run).")
    if sm.get("qualitative"):
        lines += ["", "## Qualitative episodes", ""]
        for q in sm["qualitative"]:
            lines.append(f"- `{q['instance']}` ({q['type']}): bank filmstrip [{q['filmstrip']}]({q['filmstrip']})")
            for v in q["videos"]:
                lines.append(
                    f"  - `{v['rule']}`: {'success' if v['success'] else 'failure'} — [{v['mp4']}]({v['mp4']})"
                )
    lines += [
        "",
        "Files: `episodes.jsonl` (per episode), `leaderboard.csv`, `leaderboard.json`, `success_by_type.png`.",
    ]
    (out / "leaderboard.md").write_text("\n".join(lines) + "\n")


def _draws_section(sm: dict[str, Any], rules: list[str], k: int) -> list[str]:
    suites, over, paired = sm["suites"], sm["over_draws"], sm["paired_vs_no_fix"]
    noise = sm.get("draw_noise", {})
    lines = [
        "",
        f"## Over {k} draws",
        "",
        f"Draw j > 0 adds N(0, {noise.get('sigma')}²) to every executed action from {_start(noise.get('from'))}; "
        "every rule of a draw meets the same noise. Success averaged over each instance's draws, with a 95% "
        "bootstrap interval over instances (draws stay with their instance); Δ: the paired difference to "
        "`no-fix` of the per-instance means, its paired bootstrap interval and a sign-flip test "
        f"({FLIPS:,} flips, seed 0). A rule shown with fewer draws ran on draw 0 only (K=).",
        "",
        "| rule | " + " | ".join(f"{s} | {s} Δ vs no-fix" for s in suites) + " | Avg |",
        "|" + "---|" * (2 * len(suites) + 2),
    ]
    for r in rules:
        name = r if _deployable(r) else f"**{shown(r)}**"
        cols = []
        for s in suites:
            c = over[r][s]
            kk = "" if c.get("draws", k) >= k else f" (K={c.get('draws')})"
            cols += [_pct(c, ci=True) + kk, _signed(paired.get(r, {}).get(s, {}))]
        lines.append(f"| {name} | " + " | ".join(cols) + f" | {100 * over[r]['avg']['rate']:.1f} |")
    ceil = sm.get("ceilings") or {}
    if any(v.get("C_f", {}).get("draws", 0) >= 2 for v in ceil.values()):
        lines += [
            "",
            "**Learnable ceiling**: what a selector that knew each context's expected success could reach. "
            "LODO: chosen on K − 1 draws (ties averaged), scored on the held-out one (biased low); plug-in: "
            "the max of the K-draw means (biased high). *flips*: the share of (context, option) outcomes not "
            "the same in every draw. Over the rated instances (where the trigger never fired, the episode is "
            "the one option).",
            "",
            "| suite | instances | flips | no-fix | oracle (C_f) draw 0 / over draws | ceiling (C_f) LODO / "
            "plug-in | oracle (C_f ∪ no-fix) draw 0 / over draws | ceiling (C_f ∪ no-fix) LODO / plug-in |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for s in suites:
            a, b = ceil.get(s, {}).get("C_f", {}), ceil.get(s, {}).get("C_f+no-fix", {})
            if not a:
                continue
            nf = over.get(NO_FIX, {}).get(s, {}).get("rate", math.nan)
            lines.append(
                f"| {s} | {a['contexts']} | {_p(a['flip_share'])} | {_p(nf)} | {_p(a['oracle_draw0'])} / "
                f"{_p(a['oracle_over_draws'])} | {_p(a['ceiling_lodo'])} / {_p(a['ceiling_plug_in'])} | "
                f"{_p(b.get('oracle_draw0'))} / {_p(b.get('oracle_over_draws'))} | {_p(b.get('ceiling_lodo'))} / "
                f"{_p(b.get('ceiling_plug_in'))} |"
            )
    return lines


def _start(where: str | None) -> str:
    if where == "start":
        return "the first step (each draw moves the failure context: a context of its own)"
    return "the controlled trigger's decision point (the failure context is the same in every draw)"


def _p(x: float | None) -> str:
    return "-" if x is None or math.isnan(x) else f"{100 * x:.1f}"


def _write_csv(out: Path, sm: dict[str, Any]) -> None:

    with open(out / "leaderboard.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(
            ["suite", "rule", "type", "n", "successes", "rate", "wilson_lo", "wilson_hi", "mcnemar_p_vs_no_fix"]
            + ["draws", "rate_over_draws", "boot_lo", "boot_hi", "diff_vs_no_fix", "diff_lo", "diff_hi", "sign_flip_p"]
        )
        for r in sm.get("table_rules", sm["rules"]):
            for s in sm["suites"]:
                p = sm["mcnemar_vs_no_fix"].get(r, {}).get(s, {}).get("p", "")
                o = sm.get("over_draws", {}).get(r, {}).get(s, {})
                d = sm.get("paired_vs_no_fix", {}).get(r, {}).get(s, {})
                for t in ("all", *TYPES):
                    c = sm["cells"][r][f"{s}/{t}"]
                    extra = (
                        [o.get("draws"), o.get("rate"), o.get("lo"), o.get("hi")]
                        + [d.get("diff"), d.get("lo"), d.get("hi"), d.get("p")]
                        if t == "all"
                        else [""] * 8
                    )
                    w.writerow([s, r, t, c["n"], c["k"], c["rate"], c["lo"], c["hi"], p if t == "all" else ""] + extra)


def _plot(out: Path, sm: dict[str, Any]) -> None:
    """Success by failure type per rule; the oracles as dashed / dotted lines per type (paper Fig.
    'Failure-injected LIBERO analysis' (a))."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    every = sm.get("table_rules", sm["rules"])
    suites, rules = sm["suites"], [r for r in every if r not in SHOWN and _deployable(r)]
    bounds = [r for r in every if r not in rules]
    fig, axes = plt.subplots(
        1, len(suites), figsize=(1.2 + 0.55 * len(rules) * len(TYPES) / 2 * len(suites), 3.2), squeeze=False
    )
    width = 0.8 / max(1, len(rules))
    cmap = plt.get_cmap("tab10")
    for ax, s in zip(axes[0], suites, strict=True):
        for j, r in enumerate(rules):
            xs = np.arange(len(TYPES)) + (j - (len(rules) - 1) / 2) * width
            ys = [100 * sm["cells"][r][f"{s}/{t}"]["rate"] for t in TYPES]
            ax.bar(xs, ys, width, label=r, color=cmap(j % 10))
        for b, style in zip(bounds, ("dashed", "dotted", "dashdot"), strict=False):
            for i, t in enumerate(TYPES):
                y = 100 * sm["cells"][b][f"{s}/{t}"]["rate"]
                ax.hlines(y, i - 0.45, i + 0.45, colors="k", linestyles=style, label=shown(b) if i == 0 else None)
        ax.set_xticks(np.arange(len(TYPES)), [TYPE_SHORT[t] for t in TYPES])
        ax.set_ylim(0, 100)
        ax.set_title(f"{s} ({sm['instances'][s]} instances)", fontsize=9)
        ax.set_ylabel("success (%)")
    axes[0][-1].legend(fontsize=6, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    fig.savefig(out / "success_by_type.png", dpi=150)
    plt.close(fig)
