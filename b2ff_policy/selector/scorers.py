"""Selectors as scorers: ``scores(group)`` over C_f, then no-fix (``linear.choose`` picks from them). The
App. C model (``b2ff-selector/1``) wrapped as one, and ``load_scorer`` for any selector dir (a simple one,
``linear.FORMAT``, or the App. C model). Used by the learned rules online (``rule.py``), the floor
(``cv.py``) and offline scoring (``evaluate.py``)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from b2ff_policy.selector.data import collate
from b2ff_policy.selector.linear import FORMAT, LinearSelector
from b2ff_policy.selector.train import load_selector


def selector_scores(model: Any, suite: str, group: Any, offsets: tuple[int, ...], abstain: bool = False) -> np.ndarray:
    """(|C_f|,) scores of one group, as the ``b2ff`` rule computes them online; with ``abstain``
    (|C_f| + 1,): C_f's, then no-fix's (the model's no-fix token)."""
    import torch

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
        model, meta = load_selector(path)
        return AppCScorer(model, tuple(meta["model"]["offsets"]))

    def scores(self, group: Any) -> np.ndarray:
        s = selector_scores(self.model, group.suite, group, self.offsets, abstain=self.token)
        return s if self.token else np.append(s, -np.inf)

    def probs(self, group: Any) -> np.ndarray:
        return 1.0 / (1.0 + np.exp(-self.scores(group)))


def load_scorer(path: str | Path) -> Any:
    """The selector at ``path`` as a scorer: ``scores(group)`` over C_f, then no-fix (see ``linear.choose``)."""
    path = Path(path)
    if json.loads((path / "config.json").read_text()).get("format") == FORMAT:
        return LinearSelector.load(path)
    return AppCScorer.load(path)
