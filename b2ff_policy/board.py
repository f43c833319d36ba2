"""The board's tables from finished rows: success per rule, suite and failure type, paired tests against
``no-fix``, the oracles and, over noise draws, the learnable ceiling (``report``; ``board_render`` writes
them as md, csv, json and PNG).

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

import json
import math
from collections import defaultdict
from typing import Any

import numpy as np

from b2ff_gym.instances import NO_FAILURE
from b2ff_policy import stats
from b2ff_policy.draws import SEED_DRAWS
from b2ff_policy.provenance import LEADERBOARD_SCHEMA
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


def deployable_row(rule: str) -> bool:
    """Whether a board row is a deployable rule's (not an oracle's, run or derived)."""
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
    suites: list[str],
    labels: dict[str, str],
    insts: dict[str, list[dict]],
    rules: tuple[str, ...],
    done: dict,
    *,
    seed: int = 0,
    draws: int = 1,
    draw_noise: dict[str, Any] | None = None,
    config: dict[str, Any] | None = None,
    title: str = "",
    wall_seconds: float = 0.0,
    ran_instances: int = 0,
    notes: list[str] | None = None,
) -> dict[str, Any]:
    """The board's summary from the finished rows (``done``, keyed by ``runs.row_key``) of the selected
    instances: rows ``rules`` x ``draws`` draws of ``seed``. ``draw_noise`` ({"sigma", "from"}), ``config``
    (the run's settings) and ``title`` are recorded as given. ``board_render.write`` writes it.

    An instance with a row whose failure was not injected (``injected`` false: the episode ended before
    the failure step, or no valid perturbation existed) tests no recovery: it is listed under
    ``uninjected`` and left out of every rate and pair of its suite. A standard instance (no failure
    asked for: ``--split standard``) is always rated."""
    n_draws = max(1, int(draws))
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
                    sum(x.get("candidate_sim_steps") or []) if not deployable_row(x["rule"]) else int(x["sim_steps"])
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
        "config": dict(config or {}),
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
        "draw_noise": dict(draw_noise or {"sigma": None, "from": None}),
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
        "title": title,
    }
    return summary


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
