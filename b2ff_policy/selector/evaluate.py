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


def selector_scores(model: Any, suite: str, group: Any, offsets: tuple[int, ...], abstain: bool = False) -> np.ndarray:
    """(|C_f|,) scores of one group, as the ``b2ff`` rule computes them online; with ``abstain``
    (|C_f| + 1,): C_f's, then no-fix's (the model's no-fix token)."""
    import torch

    from b2ff_policy.selector.data import collate

    n = len(group.candidates)
    with torch.no_grad():
        s = model(suite, collate([group], offsets, abstain=abstain))["scores"][0]
    s = torch.cat([s[:n], s[-1:]]) if abstain else s[:n]
    return s.numpy().astype(np.float64)


class AppCScorer:
    """The App. C model (``b2ff-selector/1``) as a scorer over C_f + {no-fix}: its logits; no-fix scores
    -inf unless the model has the no-fix token (``abstain_token``). ``probs``: sigmoid of the logits."""

    def __init__(self, model: Any, offsets: tuple[int, ...]) -> None:
        self.model, self.offsets = model, offsets
        self.n_params = sum(p.numel() for p in model.parameters())
        self.token = bool(getattr(model.cfg, "abstain_token", False))

    @staticmethod
    def load(path: str | Path) -> AppCScorer:
        from b2ff_policy.selector.train import load_selector

        model, meta = load_selector(path)
        return AppCScorer(model, tuple(meta["model"]["offsets"]))

    def scores(self, group: Any) -> np.ndarray:
        s = selector_scores(self.model, group.suite, group, self.offsets, abstain=self.token)
        return s if self.token else np.append(s, -np.inf)

    def probs(self, group: Any) -> np.ndarray:
        return 1.0 / (1.0 + np.exp(-self.scores(group)))


def offline_rows(
    selector: str | Path, run: str | Path, split: str = "test", rule: str = "b2ff"
) -> list[dict[str, Any]]:
    """One row per (instance) of the label run in ``run`` (a collect-labels or leaderboard out dir with
    ``no-fix`` and ``oracle`` rows): the ``b2ff`` (or ``b2ff-abstain``) rule's success, chosen candidate
    position and rank info; ``expected``: the chosen option's success rate over the run's draws."""

    with single_torch_thread():  # as the leaderboard's workers score online: the same floats
        return _offline_rows(selector, Path(run), split, rule)


def _offline_rows(selector: str | Path, run: Path, split: str, rule: str) -> list[dict[str, Any]]:
    from b2ff_gym.jobs import load_done
    from b2ff_policy.selector.data import load_groups
    from b2ff_policy.selector.linear import choose
    from b2ff_policy.selector.rule import load_scorer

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
