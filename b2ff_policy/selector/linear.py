"""Simple selectors beside the App. C model (issue 26, "a floor"): the best constant per suite, and linear
models on a few features of each option of C_f + {no-fix}.

Every model here scores the options of a recovery group: C_f's candidates, then no-fix (the abstain
option of ``b2ff-abstain``). ``b2ff`` takes the best of C_f; ``b2ff-abstain`` the best of all (no-fix on a
tie: doing nothing is the default). Scores of ``constant`` and ``logistic`` are success probabilities, so
they can be compared across options and scored for calibration (Brier); ``uplift`` scores are the
predicted gain over no-fix (no-fix scores 0).

Features of an option (observable online: never the failure type, its bin or the instance): which option
it is (its offset delta, or no-fix), the recovery index f, the suite, and the geometry of the policy's
``encode`` space: cosine and distance between encode(o_f) and encode(c), whether c is C_f's nearest, and
how far o_f moved from the oldest observation of H_f. A shared model crosses them with the suite and the
option; a per-suite model fits each suite alone. Weights are safetensors + JSON, never pickle.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from safetensors.numpy import load_file, save_file

from b2ff_policy.selector.data import Group

SUITES = ("Object", "Spatial", "Goal", "Long")
OPTIONS = (-1, 0, 1, 2, 4, "no-fix")  # Delta (paper Sec. 4.1), then the abstain option
FORMAT = "b2ff-selector-linear/1"
KINDS = ("constant", "logistic", "uplift")


def _geometry(g: Group) -> tuple[NDArray[np.float64], NDArray[np.float64], float]:
    """(cos, relative distance) of each candidate to o_f, and o_f's relative motion over H_f."""
    z = np.asarray(g.obs, np.float64)
    c = np.asarray(g.candidates, np.float64)
    nz = np.linalg.norm(z) + 1e-8
    cos = c @ z / (np.linalg.norm(c, axis=1) * nz + 1e-8)
    dist = np.linalg.norm(c - z, axis=1) / nz
    motion = float(np.linalg.norm(z - np.asarray(g.history[0], np.float64)) / nz) if len(g.history) else 0.0
    return cos, dist, motion


def option_index(g: Group) -> NDArray[np.int64]:
    """(C + 1,) position of each option in ``OPTIONS`` (an offset outside Delta: the nearest one)."""
    offs = np.asarray(OPTIONS[:-1])
    idx = [int(np.argmin(np.abs(offs - int(o)))) for o in g.offsets]
    return np.asarray([*idx, len(OPTIONS) - 1], np.int64)


def base_features(g: Group) -> dict[str, NDArray[np.float64]]:
    """The per-option base features (C + 1 rows each): the ten or so the issue names."""
    cos, dist, motion = _geometry(g)
    n = len(g.candidates)
    pad = lambda x: np.append(np.asarray(x, np.float64), 0.0)  # noqa: E731 - no-fix has no milestone
    nearest = np.zeros(n)
    nearest[int(np.argmax(cos))] = 1.0
    return {
        "cos": pad(cos),
        "dist": pad(dist),
        "nearest": pad(nearest),
        "f": np.full(n + 1, g.f / 10.0),
        "motion": np.full(n + 1, motion),
    }


def feature_names(per_suite: bool) -> list[str]:
    opts = [f"opt={o}" for o in OPTIONS]
    names = [*opts, "cos", "dist", "nearest"]
    names += [f"{o}*f" for o in opts] + [f"{o}*motion" for o in opts]
    if not per_suite:
        names += [f"{o}*{s}" for s in SUITES for o in opts] + [f"{x}*{s}" for s in SUITES for x in ("cos", "dist")]
    return names


def option_features(g: Group, per_suite: bool) -> NDArray[np.float64]:
    """(C + 1, F) features of C_f's candidates and no-fix (names: ``feature_names``)."""
    b = base_features(g)
    onehot = np.eye(len(OPTIONS))[option_index(g)]
    cols = [onehot, b["cos"][:, None], b["dist"][:, None], b["nearest"][:, None]]
    cols += [onehot * b["f"][:, None], onehot * b["motion"][:, None]]
    if not per_suite:
        s = np.asarray([float(g.suite == x) for x in SUITES])
        cols += [onehot * s[k] for k in range(len(SUITES))]
        cols += [np.stack([b["cos"] * s[k], b["dist"] * s[k]], 1) for k in range(len(SUITES))]
    return np.concatenate(cols, axis=1)


def choose(scores: NDArray[np.float64], abstain: bool) -> int:
    """The chosen option: the best of C_f (``b2ff``), or of C_f + {no-fix} (``b2ff-abstain``; no-fix on
    a tie). Index C (= len(scores) - 1) is no-fix."""
    c = len(scores) - 1
    best = int(np.argmax(scores[:c]))
    if abstain and scores[c] >= scores[best]:
        return c
    return best


@dataclasses.dataclass(frozen=True)
class LinearConfig:
    """One simple selector: its kind, its regularisation, shared or per suite."""

    kind: str = "logistic"  # constant | logistic | uplift
    l2: float = 1.0  # ridge penalty on the weights (the intercept is free)
    per_suite: bool = False  # one model per suite instead of one shared, suite-crossed model
    # added to no-fix's score: b2ff-abstain recovers only when an option beats doing nothing by this much
    # (a probability for constant / logistic, a success-rate gain for uplift); b2ff never sees it
    margin: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"kind {self.kind!r} is not one of {', '.join(KINDS)}")


class LinearSelector:
    """A fitted constant, logistic or uplift selector: ``scores(group)`` over C_f + {no-fix}."""

    def __init__(self, cfg: LinearConfig, params: dict[str, NDArray[np.float64]], meta: dict[str, Any]) -> None:
        self.cfg, self.params, self.meta = cfg, params, meta
        # what the rule must encode online: a constant reads C_f's offsets alone; the features read
        # encode(o_f), encode(C_f) and the oldest observation of H_f (its motion)
        self.inputs = "offsets" if cfg.kind == "constant" else "oldest"

    def _key(self, suite: str) -> str:
        if suite not in self.meta["suites"]:
            raise ValueError(f"this selector was fitted on {', '.join(self.meta['suites'])}, not {suite!r}")
        return suite if (self.cfg.per_suite or self.cfg.kind == "constant") else "all"

    def scores(self, g: Group) -> NDArray[np.float64]:
        """(C + 1,) scores of C_f's candidates and no-fix (no-fix's with the margin added)."""
        out = self._raw(g)
        out[-1] += self.cfg.margin
        return out

    def probs(self, g: Group) -> NDArray[np.float64] | None:
        """Success probabilities of the options (None for uplift, whose scores are gains)."""
        return None if self.cfg.kind == "uplift" else self._raw(g)

    def _raw(self, g: Group) -> NDArray[np.float64]:
        k = self._key(g.suite)
        if self.cfg.kind == "constant":
            out = np.asarray(self.params[f"{k}/rate"])[option_index(g)].astype(np.float64)
        else:
            x = (option_features(g, self.cfg.per_suite) - self.params[f"{k}/mean"]) / self.params[f"{k}/std"]
            out = x @ self.params[f"{k}/weight"] + float(self.params[f"{k}/bias"][0])
            if self.cfg.kind == "logistic":
                out = 1.0 / (1.0 + np.exp(-out))
            else:
                out[-1] = 0.0  # uplift over no-fix: no-fix itself gains nothing
        return out

    def save(self, out: str | Path, extra: dict[str, Any] | None = None) -> Path:

        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        save_file(
            {k: np.ascontiguousarray(v, np.float64) for k, v in self.params.items()}, str(out / "model.safetensors")
        )
        meta = {"format": FORMAT, "linear": dataclasses.asdict(self.cfg), **self.meta, **(extra or {})}
        (out / "config.json").write_text(json.dumps(meta, indent=1, default=str) + "\n")
        return out

    @staticmethod
    def load(path: str | Path) -> LinearSelector:

        path = Path(path)
        meta = json.loads((path / "config.json").read_text())
        if meta.get("format") != FORMAT:
            raise ValueError(f"{path} is not a {FORMAT} selector (format {meta.get('format')!r})")
        params = dict(load_file(str(path / "model.safetensors")))
        return LinearSelector(LinearConfig(**meta["linear"]), params, meta)


def _weights(groups: Sequence[Group]) -> NDArray[np.float64]:
    """Each group weighs its number of draws (every labelled episode counts once)."""
    return np.asarray([max(1, g.draws) for g in groups], np.float64)


def fit_linear(cfg: LinearConfig, groups: Sequence[Group]) -> LinearSelector:
    """Fit on groups with a known no-fix rate (soft labels: each option's success rate over draws)."""
    groups = [g for g in groups if g.no_fix_rate is not None]
    if not groups:
        raise ValueError("no groups with a no-fix rate to fit on (collect labels with the no-fix rule)")
    suites = sorted({g.suite for g in groups})
    params: dict[str, NDArray[np.float64]] = {}
    if cfg.kind == "constant":
        for s in suites:
            gs = [g for g in groups if g.suite == s]
            num, den = np.zeros(len(OPTIONS)), np.zeros(len(OPTIONS))
            for g, w in zip(gs, _weights(gs), strict=True):
                np.add.at(num, option_index(g), w * g.option_rates())
                np.add.at(den, option_index(g), w)
            params[f"{s}/rate"] = np.where(den > 0, num / np.maximum(den, 1e-12), 0.0)
    else:
        parts = {s: [g for g in groups if g.suite == s] for s in suites} if cfg.per_suite else {"all": list(groups)}
        for k, gs in parts.items():
            params.update({f"{k}/{n}": v for n, v in _fit_part(cfg, gs).items()})
    meta = {"suites": suites, "features": feature_names(cfg.per_suite), "options": [str(o) for o in OPTIONS]}
    return LinearSelector(cfg, params, meta)


def _fit_part(cfg: LinearConfig, groups: Sequence[Group]) -> dict[str, NDArray[np.float64]]:
    xs, ys, ws = [], [], []
    for g, w in zip(groups, _weights(groups), strict=True):
        x, r = option_features(g, cfg.per_suite), g.option_rates()
        if cfg.kind == "uplift":  # candidates only: target rate_c - rate_no-fix
            x, r = x[:-1], r[:-1] - r[-1]
        xs.append(x)
        ys.append(r)
        ws.append(np.full(len(r), w))
    x, y, w = np.concatenate(xs), np.concatenate(ys), np.concatenate(ws)
    mean, std = x.mean(0), x.std(0)
    std = np.where(std > 1e-8, std, 1.0)
    xn = (x - mean) / std
    if cfg.kind == "uplift":
        weight, bias = _ridge(xn, y, w, cfg.l2)
    else:
        weight, bias = _logistic(xn, y, w, cfg.l2)
    return {"mean": mean, "std": std, "weight": weight, "bias": np.asarray([bias])}


def _ridge(x: NDArray, y: NDArray, w: NDArray, l2: float) -> tuple[NDArray, float]:
    xb = np.concatenate([x, np.ones((len(x), 1))], 1)
    pen = np.eye(xb.shape[1]) * l2
    pen[-1, -1] = 0.0
    sol = np.linalg.solve(xb.T @ (xb * w[:, None]) + pen, xb.T @ (w * y))
    return sol[:-1], float(sol[-1])


def _logistic(x: NDArray, y: NDArray, w: NDArray, l2: float, iters: int = 100) -> tuple[NDArray, float]:
    """Weighted BCE on soft targets + l2/2 |w|^2, by Newton's method (convex: deterministic, exact)."""
    xb = np.concatenate([x, np.ones((len(x), 1))], 1)
    pen = np.full(xb.shape[1], l2)
    pen[-1] = 0.0
    beta = np.zeros(xb.shape[1])
    for _ in range(iters):
        p = 1.0 / (1.0 + np.exp(-(xb @ beta)))
        grad = xb.T @ (w * (p - y)) + pen * beta
        hess = xb.T @ (xb * (w * p * (1 - p))[:, None]) + np.diag(pen) + 1e-9 * np.eye(len(beta))
        step = np.linalg.solve(hess, grad)
        beta -= step
        if np.abs(step).max() < 1e-10:
            break
    return beta[:-1], float(beta[-1])
