"""The board's statistics: intervals, paired tests, oracles and the learnable ceiling over noise draws.

Everything here is numpy on plain arrays, so it is tested on hand-made tables where the answer is known.
An *outcome table* is one context's ``(K, O)`` boolean array: K draws (``b2ff_policy.draws``) of O
options (the candidates of C_f, optionally with ``no-fix`` as one more column). Per instance, a rule's
success over draws is the mean of its K outcomes; intervals resample instances, draws staying with
their instance.

- ``oracle_draw0``: the paper's candidate oracle (App. F), max over options on draw 0 alone.
- ``oracle_over_draws``: the same oracle in each draw, averaged: still max-of-noisy-outcomes per draw.
- ``ceiling_plug_in``: max over options of the K-draw mean: what a selector that knew each context's
  expected success would reach, estimated with the max of noisy means (biased high).
- ``ceiling_lodo``: leave one draw out: choose on the other K - 1 draws (ties averaged), score on the
  held-out draw, averaged over held-out draws (biased low: the choice sees K - 1 draws only).

A context whose five options are independent fair coins has an expected ceiling of 50 %, while its
draw-0 oracle is 1 - 2^-5 = 97 %: the gap is luck that no selector can learn.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

Table = NDArray[np.bool_]  # (K, O) outcomes of one context: K draws, O options


def wilson(k: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score 95% interval of k successes in n trials."""
    if n == 0:
        return (math.nan, math.nan)
    p = k / n
    den = 1 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, mid - half), min(1.0, mid + half))


def mcnemar_exact(b: int, c: int) -> float:
    """Two-sided exact McNemar p-value: b, c = discordant pairs (rule only / baseline only succeeded)."""
    m = b + c
    if m == 0:
        return 1.0
    tail = sum(math.comb(m, i) for i in range(min(b, c) + 1)) / 2**m
    return min(1.0, 2 * tail)


def bootstrap_ci(
    values: Sequence[float], *, resamples: int = 10_000, seed: int = 0, level: float = 0.95
) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean of per-instance ``values`` (instances resampled with
    replacement; an instance's draws are already averaged into its value). NaN for no values."""
    v = np.asarray(values, np.float64)
    if v.size == 0:
        return (math.nan, math.nan)
    rng = np.random.default_rng(seed)
    means = np.empty(resamples)
    for k in range(0, resamples, 1000):  # in blocks: (1000, N) indices at a time
        m = min(1000, resamples - k)
        means[k : k + m] = v[rng.integers(0, v.size, (m, v.size))].mean(axis=1)
    a = (1 - level) / 2
    return (float(np.quantile(means, a)), float(np.quantile(means, 1 - a)))


def sign_flip_test(diffs: Sequence[float], *, flips: int = 100_000, seed: int = 0) -> float:
    """Two-sided Monte-Carlo sign-flip (paired permutation) p-value of mean(``diffs``) = 0: each
    instance's paired difference (rule − baseline, averaged over its draws) keeps or flips its sign at
    random; p = (1 + #{|flipped mean| >= |observed mean|}) / (1 + flips). 1.0 when every diff is 0."""
    d = np.asarray(diffs, np.float64)
    if d.size == 0 or not np.any(d):
        return 1.0
    obs = abs(d.mean()) - 1e-12  # ties count as at least as extreme
    rng = np.random.default_rng(seed)
    hits = 0
    for k in range(0, flips, 5000):
        m = min(5000, flips - k)
        signs = rng.integers(0, 2, (m, d.size), dtype=np.int8) * 2 - 1
        hits += int(np.count_nonzero(np.abs(signs @ d) / d.size >= obs))
    return (1 + hits) / (1 + flips)


def oracle_draw0(tables: Sequence[Table]) -> float:
    """Mean over contexts of max over options on draw 0 (the paper's candidate oracle)."""
    return _mean([float(np.asarray(t, bool)[0].any()) for t in tables])


def oracle_over_draws(tables: Sequence[Table]) -> float:
    """Mean over contexts of (mean over draws of max over options)."""
    return _mean([float(np.asarray(t, bool).any(axis=1).mean()) for t in tables])


def ceiling_plug_in(tables: Sequence[Table]) -> float:
    """Mean over contexts of max over options of the K-draw mean (biased high)."""
    return _mean([float(np.asarray(t, np.float64).mean(axis=0).max()) for t in tables])


def lodo_value(table: Table) -> float:
    """One context's leave-one-draw-out ceiling: for each draw, the options best on the other draws
    (ties averaged) scored on that draw; the mean over draws. NaN when K < 2."""
    t = np.asarray(table, np.float64)
    k = t.shape[0]
    if k < 2:
        return math.nan
    total = t.sum(axis=0)
    out = 0.0
    for j in range(k):
        rest = (total - t[j]) / (k - 1)
        best = np.flatnonzero(rest >= rest.max() - 1e-12)
        out += t[j, best].mean()
    return out / k


def ceiling_lodo(tables: Sequence[Table]) -> float:
    """Mean over contexts of ``lodo_value`` (biased low); NaN if no context has K >= 2."""
    return _mean([v for v in (lodo_value(t) for t in tables) if not math.isnan(v)])


def flip_share(tables: Sequence[Table]) -> float:
    """The share of (context, option) outcomes that are not the same in every draw (contexts with K >= 2)."""
    flips = n = 0
    for t in tables:
        t = np.asarray(t, bool)
        if t.shape[0] < 2:
            continue
        flips += int(np.count_nonzero(t.any(axis=0) & ~t.all(axis=0)))
        n += t.shape[1]
    return flips / n if n else math.nan


def option_means(tables: Sequence[Table], column: int) -> float:
    """Mean over contexts of option ``column``'s success over draws (contexts that have it)."""
    return _mean([float(np.asarray(t, np.float64)[:, column].mean()) for t in tables if t.shape[1] > column])


def with_column(table: Table, column: Sequence[bool]) -> Table:
    """``table`` with one more option (e.g. no-fix's K outcomes) as its last column."""
    t = np.asarray(table, bool)
    c = np.asarray(column, bool).reshape(-1, 1)
    if len(c) != len(t):
        raise ValueError(f"a column of {len(c)} draws for a table of {len(t)}")
    return np.concatenate([t, c], axis=1)


def ceiling_summary(tables: Sequence[Table]) -> dict[str, float]:
    """The oracles and both ceiling estimates of a set of contexts' tables (fractions in [0, 1])."""
    return {
        "contexts": len(tables),
        "oracle_draw0": oracle_draw0(tables),
        "oracle_over_draws": oracle_over_draws(tables),
        "ceiling_lodo": ceiling_lodo(tables),
        "ceiling_plug_in": ceiling_plug_in(tables),
        "flip_share": flip_share(tables),
    }


def _mean(xs: Sequence[float]) -> float:
    return float(np.mean(xs)) if len(xs) else math.nan
