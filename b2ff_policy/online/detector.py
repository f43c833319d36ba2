"""The online trigger measured as a failure detector (issue: detection, delay, false triggers, ROC).

Reads board rows of the online trigger (``b2ff leaderboard --trigger online``: the ``no-fix@online`` rows,
the nominal continuation with every metric's value logged after each chunk, ``trigger_values``):

- on injected instances (``test``): the first crossing k* of a metric (or of a suite's OR set) against the
  injection's chunk e (``recovery_entry``). Detected: k* >= e, with delay k* - e decision chunks (0: the
  controlled trigger's own decision point). A crossing before e is a false trigger: the one window is
  spent before the failure, so that instance counts as not detected.
- on nominal episodes from the standard init states (``--split standard``): any crossing is a false
  trigger; the share of episodes with one.

Thresholds are swept offline over the logged values (one run, not one run per threshold): the ROC has
the detection rate against the nominal false-trigger share, and its AUC. The OR set is swept as one
score, each metric's value over its calibrated threshold, maxed over the set (1 is the calibrated point).
"""

from __future__ import annotations

from typing import Any

import numpy as np

OR = "OR"  # the suite's enabled set, ORed


def value_matrix(row: dict[str, Any], metrics: tuple[str, ...], thresholds: dict[str, float] | None) -> np.ndarray:
    """(K, len(metrics)) per-chunk values of a row; over the thresholds where given (OR scores)."""
    vals = row.get("trigger_values") or []
    m = np.asarray([[float(v[x]) for x in metrics] for v in vals], np.float64).reshape(len(vals), len(metrics))
    if thresholds is not None:
        m = m / np.asarray([max(thresholds[x], 1e-12) for x in metrics])
    return m


def score_series(row: dict[str, Any], name: str, enabled: tuple[str, ...], thresholds: dict[str, float]) -> np.ndarray:
    """(K,) a row's score per chunk, k = 1..K: the metric's value, or for ``OR`` the max of value over threshold."""
    if name == OR:
        m = value_matrix(row, enabled, thresholds)
        return m.max(1) if m.shape[1] else np.zeros(len(m))
    return value_matrix(row, (name,), None)[:, 0]


def first_crossing(series: np.ndarray, tau: float) -> int | None:
    """k (1-based) of the first chunk whose score exceeds ``tau``."""
    hit = np.flatnonzero(series > tau)
    return int(hit[0]) + 1 if len(hit) else None


def outcome(series: np.ndarray, tau: float, entry: int | None) -> dict[str, Any]:
    """One injected episode at threshold ``tau``: detected (after the injection), its delay, or early."""
    k = first_crossing(series, tau)
    if entry is None:
        return {"k": k, "detected": False, "early": k is not None, "delay": None}
    early = k is not None and k < entry
    detected = k is not None and not early
    return {"k": k, "detected": detected, "early": early, "delay": k - entry if detected else None}


def _kinds(enabled: tuple[str, ...], every: tuple[str, ...]) -> tuple[str, ...]:
    return (*every, OR) if enabled else every


def suite_detector(
    injected: list[dict[str, Any]],
    nominal: list[dict[str, Any]],
    enabled: tuple[str, ...],
    thresholds: dict[str, float],
    types: tuple[str, ...],
) -> dict[str, Any]:
    """Per metric and for the OR set: at the calibrated thresholds, detection, delay and early triggers per
    failure type, false triggers on nominal episodes; over a threshold sweep, the ROC and its AUC."""
    out: dict[str, Any] = {}
    for name in _kinds(enabled, tuple(thresholds)):
        tau = 1.0 if name == OR else thresholds[name]
        series = [score_series(r, name, enabled, thresholds) for r in injected]
        entries = [r.get("recovery_entry") for r in injected]
        nom = [score_series(r, name, enabled, thresholds) for r in nominal]
        at = [outcome(s, tau, e) for s, e in zip(series, entries, strict=True)]
        per_type = {}
        for t in (*types, "all"):
            sel = [o for o, r in zip(at, injected, strict=True) if t == "all" or r["type"] == t]
            delays = [o["delay"] for o in sel if o["delay"] is not None]
            per_type[t] = {
                "n": len(sel),
                "detected": sum(o["detected"] for o in sel) / len(sel) if sel else float("nan"),
                "early": sum(o["early"] for o in sel) / len(sel) if sel else float("nan"),
                "delay_median": float(np.median(delays)) if delays else float("nan"),
                "delay_mean": float(np.mean(delays)) if delays else float("nan"),
            }
        false = [first_crossing(s, tau) is not None for s in nom]
        fpr, tpr, auc = roc(series, entries, nom)
        out[name] = {
            "threshold": tau,
            "per_type": per_type,
            "nominal_episodes": len(nom),
            "false_trigger_share": sum(false) / len(false) if false else float("nan"),
            "roc": {"fpr": fpr.tolist(), "tpr": tpr.tolist()},
            "auc": auc,
        }
    return out


def roc(
    series: list[np.ndarray], entries: list[int | None], nominal: list[np.ndarray], points: int = 200
) -> tuple[np.ndarray, np.ndarray, float]:
    """Detection rate (after the injection, none before) against the nominal false-trigger share, over
    thresholds at the quantiles of every logged value. A low threshold fires before the injection, so
    detection is not monotone in the threshold: the curve is its upper envelope (the best detection at
    a false-trigger share of at most x) and the AUC the trapezoid area under it."""
    allv = np.concatenate([s for s in series + nominal if len(s)] or [np.zeros(1)])
    taus = np.unique(np.concatenate([np.quantile(allv, np.linspace(0, 1, points)), [allv.max() + 1, allv.min() - 1]]))
    fpr, tpr = [], []
    for tau in taus:
        fpr.append(np.mean([first_crossing(s, tau) is not None for s in nominal]) if nominal else np.nan)
        tpr.append(
            np.mean([outcome(s, tau, e)["detected"] for s, e in zip(series, entries, strict=True)])
            if series
            else np.nan
        )
    f, t = np.asarray(fpr), np.asarray(tpr)
    order = np.lexsort((-t, f))
    f, t = f[order], np.maximum.accumulate(t[order])  # the best detection at a false-trigger share <= f
    f, t = np.concatenate([[0.0], f, [1.0]]), np.concatenate([[0.0], t, [t[-1] if len(t) else 0.0]])
    return f, t, float(np.sum(np.diff(f) * (t[1:] + t[:-1]) / 2))
