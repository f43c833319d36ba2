"""Offline scoring: a selector's success from a label run alone (paper App. D.3 groups, ``test`` split).

With a deterministic policy, a rule that holds one bank candidate for the window reproduces that
candidate's labelled branch, so the ``b2ff`` rule's episode on an instance is known without running
it: where the trigger fired, the label of the candidate the selector ranks first; elsewhere the
episode never left nominal execution, i.e. the ``no-fix`` row. Each group is scored alone (a batch of
one), exactly as the rule scores it online.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from b2ff_gym.jobs import load_done
from b2ff_policy.runs import row_key, single_torch_thread
from b2ff_policy.selector.data import load_groups
from b2ff_policy.selector.linear import choose
from b2ff_policy.selector.scorers import load_scorer


def offline_rows(
    selector: str | Path, run: str | Path, split: str = "test", rule: str = "b2ff"
) -> list[dict[str, Any]]:
    """One row per (instance) of the label run in ``run`` (a collect-labels or leaderboard out dir with
    ``no-fix`` and ``oracle`` rows): the ``b2ff`` (or ``b2ff-abstain``) rule's success, chosen candidate
    position and rank info; ``expected``: the chosen option's success rate over the run's draws."""
    with single_torch_thread():  # as the leaderboard's workers score online: the same floats
        return _offline_rows(selector, Path(run), split, rule)


def _offline_rows(selector: str | Path, run: Path, split: str, rule: str) -> list[dict[str, Any]]:

    if rule not in ("b2ff", "b2ff-abstain"):
        raise ValueError(f"offline scoring is for the b2ff and b2ff-abstain rules, not {rule!r}")
    scorer = load_scorer(selector)
    rows = load_done(run / "episodes.jsonl", row_key)
    groups = {(g.suite, g.instance): g for g in load_groups(sorted(run.glob(f"oracle_*_{split}.hdf5")))}
    out = []
    for (pol, inst, r_name, seed, draw), r in sorted(rows.items()):
        if r_name != "no-fix" or draw != 0:  # draw 0: the labels' own context (o_f, C_f) and outcomes
            continue
        orow = rows.get((pol, inst, "oracle", seed, 0))
        g = groups.get((r["suite"], inst))
        row = {"suite": r["suite"], "instance": inst, "type": r["type"], "seed": seed, "policy": pol, "rule": rule}
        row["injected"] = bool(r["injected"]) and (orow is None or bool(orow["injected"]))
        if g is None or not (orow and orow.get("labels")):
            row.update(success=bool(r["success"]), context=False, chosen=None, rank_success=None, abstained=None)
        else:
            s = np.asarray(scorer.scores(g), np.float64)
            pick = choose(s, rule == "b2ff-abstain")
            order = np.argsort(-s[:-1], kind="stable")
            abstained = pick == len(g.candidates)
            row.update(
                success=bool(r["success"]) if abstained else bool(g.labels[pick]),
                expected=float(g.option_rates()[pick]) if g.no_fix_rate is not None or not abstained else None,
                context=True,
                abstained=bool(abstained),
                chosen=None if abstained else int(pick),
                chosen_offset=None if abstained else int(g.offsets[pick]),
                rank_success=[bool(g.labels[i]) for i in order],  # success of the rank-1..|C_f| candidate
                oracle=bool(g.labels.any()),
                no_fix=bool(r["success"]),
            )
        out.append(row)
    return out


def summarize(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Per suite over injected instances: b2ff success, and the rank diagnostic (success by rank)."""
    out: dict[str, Any] = {}
    for s in sorted({r["suite"] for r in rows}):
        rs = [r for r in rows if r["suite"] == s and r["injected"]]
        ctx = [r for r in rs if r["context"]]
        ranks = [
            float(np.mean([r["rank_success"][k] for r in ctx if len(r["rank_success"]) > k]))
            if any(len(r["rank_success"]) > k for r in ctx)
            else float("nan")
            for k in range(5)
        ]
        out[s] = {
            "n": len(rs),
            "b2ff": float(np.mean([r["success"] for r in rs])) if rs else float("nan"),
            "contexts": len(ctx),
            "rank_success": ranks,
        }
    return out


def write(rows: list[dict[str, Any]], path: Path) -> None:
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
