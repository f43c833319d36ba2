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

from b2ff_policy.runs import row_key, single_torch_thread


def selector_scores(model: Any, suite: str, group: Any, offsets: tuple[int, ...]) -> np.ndarray:
    """(|C_f|,) scores of one group, as the ``b2ff`` rule computes them online."""
    import torch

    from b2ff_policy.selector.data import collate

    with torch.no_grad():
        s = model(suite, collate([group], offsets))["scores"][0, : len(group.candidates)]
    return s.numpy().astype(np.float64)


def offline_rows(selector: str | Path, run: str | Path, split: str = "test") -> list[dict[str, Any]]:
    """One row per (instance) of the label run in ``run`` (a collect-labels or leaderboard out dir with
    ``no-fix`` and ``oracle`` rows): the ``b2ff`` rule's success, chosen candidate position and rank info."""

    with single_torch_thread():  # as the leaderboard's workers score online: the same floats
        return _offline_rows(selector, Path(run), split)


def _offline_rows(selector: str | Path, run: Path, split: str) -> list[dict[str, Any]]:
    from b2ff_gym.jobs import load_done
    from b2ff_policy.selector.data import load_groups
    from b2ff_policy.selector.train import load_selector

    model, meta = load_selector(selector)
    offsets = tuple(meta["model"]["offsets"])
    rows = load_done(run / "episodes.jsonl", row_key)
    groups = {(g.suite, g.instance): g for g in load_groups(sorted(run.glob(f"oracle_*_{split}.hdf5")))}
    out = []
    for (pol, inst, rule, seed, draw), r in sorted(rows.items()):
        if rule != "no-fix" or draw != 0:  # draw 0: the labels' own context (o_f, C_f) and outcomes
            continue
        orow = rows.get((pol, inst, "oracle", seed, 0))
        g = groups.get((r["suite"], inst))
        row = {"suite": r["suite"], "instance": inst, "type": r["type"], "seed": seed, "policy": pol}
        row["injected"] = bool(r["injected"]) and (orow is None or bool(orow["injected"]))
        if g is None or not (orow and orow.get("labels")):
            row.update(success=bool(r["success"]), context=False, chosen=None, rank_success=None)
        else:
            s = selector_scores(model, g.suite, g, offsets)
            order = np.argsort(-s, kind="stable")
            row.update(
                success=bool(g.labels[order[0]]),
                context=True,
                chosen=int(order[0]),
                chosen_offset=int(g.offsets[order[0]]),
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
