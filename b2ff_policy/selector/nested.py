"""The deployable gain of a policy's labels (issue 39, "What decides"): what ``b2ff-abstain`` gains over
``no-fix`` on init states its selector never saw, chosen exactly as ``b2ff select-selector`` chooses it.

Nested grouped cross-validation. The outer folds split the train contexts by (suite, task, init state);
on each outer training part the whole ``select-selector`` procedure runs (its held-out init states, its
inner k-fold CV over the floor's learners, the one-SE choice, the fall-back to the best constant, the
refit: ``cv.decide``), and the shipped scorers are scored on the outer test fold. Per context the score
is the success rate over draws of the chosen option. Reported, pooled and per suite, each minus
``no-fix`` on the same contexts, with 95 % bootstrap intervals over init states (a key's contexts move
together):

- **G_sel**: ``b2ff-abstain`` as chosen (and ``b2ff``, which must act);
- **G_const**: the best constant option per suite, fitted on the outer training part;
- the mean of each offset of Delta minus ``no-fix``, per failure type;
- the LODO ceiling over C_f and no-fix (per context, the options best on the other draws scored on the
  held-out draw): beside G_sel, never instead of it;
- with ``baseline`` label dirs (the shipped policy's): ``b2ff-abstain`` minus the baseline's ``no-fix`` on
  the same instances (another policy's contexts differ; the instance is the pairing unit).

``python benchmarks/deployable_gain.py`` writes ``gain.json`` / ``gain.md`` and publishes the table.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections import defaultdict
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from b2ff_policy import stats
from b2ff_policy.runs import single_torch_thread
from b2ff_policy.selector.cv import MODES, decide, learners, load_all
from b2ff_policy.selector.data import Group, key_fraction
from b2ff_policy.selector.linear import choose

OFFSETS = (-1, 0, 1, 2, 4)
OUTER_SEED = 1000  # the outer folds' hash seed, apart from the inner folds' and the held-out part's
# the floor's learners as the shipped selectors were chosen (results/selector_cv.md, 2026-12-17 11:19): all
# but the full App. C net ("appc", 6.2M parameters, minutes per fit), which that run left out
DEFAULT_LEARNERS = tuple(n for n in learners() if n != "appc")


@dataclasses.dataclass(frozen=True)
class GainConfig:
    """The deployable gain of one label set by nested grouped CV (issue 39)."""

    labels: tuple[Path, ...] = (Path("runs/labels/train_draws"),)  # collect-labels dirs (noise after the trigger)
    extra: tuple[Path, ...] = ()  # --draw-from start label dirs: training contexts only, never scored
    outer_folds: int = 5  # outer folds by (suite, task, init state)
    folds: int = 5  # select-selector's inner CV folds
    holdout: float = 0.2  # select-selector's held-out init states, inside each outer training part
    seed: int = 0
    learners: tuple[str, ...] = ()  # empty: DEFAULT_LEARNERS
    baseline: tuple[Path, ...] = ()  # label dirs of the shipped policy: b2ff-abstain minus its no-fix per instance
    resamples: int = 10_000  # bootstrap resamples over init states
    out: Path = Path("runs/deployable_gain")


def outer_fold(g: Group, folds: int, seed: int) -> int:
    return min(folds - 1, int(key_fraction(g.key, seed + OUTER_SEED) * folds))


def _lodo(g: Group) -> float:
    """Leave-one-draw-out ceiling of one context over C_f and no-fix (NaN with one draw or no no-fix)."""
    if g.outcomes is None or g.draws < 2 or np.isnan(g.outcomes[:, -1]).any():
        return math.nan
    return stats.lodo_value(g.outcomes)


def score_fold(test: Sequence[Group], shipped: dict[str, Any], constant: Any) -> list[dict[str, Any]]:
    """Per test context: no-fix's rate, each rule's chosen option and its rate, each offset's rate."""
    rows = []
    for g in test:
        r = g.option_rates()
        row: dict[str, Any] = {
            "suite": g.suite,
            "instance": g.instance,
            "type": g.type,
            "key": list(g.key),
            "no-fix": float(r[-1]),
            "lodo": _lodo(g),
            "offsets": {int(o): float(r[i]) for i, o in enumerate(g.offsets)},
        }
        for mode, ab in MODES.items():
            i = choose(np.asarray(shipped[mode].scores(g), np.float64), ab)
            row[mode] = float(r[i])
            row[f"{mode}_choice"] = "no-fix" if i == len(g.candidates) else int(g.offsets[i])
        i = choose(np.asarray(constant.scores(g), np.float64), True)
        row["const"] = float(r[i])
        row["const_choice"] = "no-fix" if i == len(g.candidates) else int(g.offsets[i])
        rows.append(row)
    return rows


def _by_key(rows: Sequence[dict[str, Any]], value: Callable[[dict[str, Any]], float]) -> list[float]:
    """Per init state (key), the mean of ``value`` over its contexts (NaNs left out; keys with none too)."""
    per: dict[tuple, list[float]] = defaultdict(list)
    for r in rows:
        v = value(r)
        if not math.isnan(v):
            per[tuple(r["key"])].append(v)
    return [float(np.mean(v)) for v in per.values()]


def summarize(rows: Sequence[dict[str, Any]], resamples: int, seed: int) -> dict[str, Any]:
    """Means and 95 % bootstrap intervals over init states of each gain, pooled and per suite; and each
    offset minus no-fix per (suite and pooled) x failure type."""

    def gain(vals: list[float]) -> dict[str, Any]:
        lo, hi = stats.bootstrap_ci(vals, resamples=resamples, seed=seed)
        return {"mean": float(np.mean(vals)) if vals else math.nan, "lo": lo, "hi": hi, "n_keys": len(vals)}

    out: dict[str, Any] = {}
    suites = sorted({r["suite"] for r in rows})
    for suite in [*suites, "all"]:
        rs = [r for r in rows if suite in ("all", r["suite"])]
        if not rs:
            continue
        s: dict[str, Any] = {"contexts": len(rs), "no-fix": float(np.mean([r["no-fix"] for r in rs]))}
        for name in ("b2ff-abstain", "b2ff", "const"):
            s[name] = float(np.mean([r[name] for r in rs]))
            s[f"G_{name}"] = gain(_by_key(rs, lambda r, n=name: r[n] - r["no-fix"]))
        s["lodo"] = (
            float(np.nanmean([r["lodo"] for r in rs])) if any(not math.isnan(r["lodo"]) for r in rs) else math.nan
        )
        s["G_lodo"] = gain(_by_key(rs, lambda r: r["lodo"] - r["no-fix"]))
        s["abstained"] = float(np.mean([r["b2ff-abstain_choice"] == "no-fix" for r in rs]))
        if any("baseline_no-fix" in r for r in rs):
            s["G_vs_baseline"] = gain(_by_key(rs, lambda r: r["b2ff-abstain"] - r.get("baseline_no-fix", math.nan)))
        types: dict[str, Any] = {}
        for t in sorted({r["type"] for r in rs}):
            rt = [r for r in rs if r["type"] == t]
            types[t] = {
                "contexts": len(rt),
                "no-fix": float(np.mean([r["no-fix"] for r in rt])),
                "offsets": {  # keyed by str(offset): the same in memory and in gain.json
                    str(o): float(np.mean(v))
                    if (v := [r["offsets"][o] - r["no-fix"] for r in rt if o in r["offsets"]])
                    else math.nan
                    for o in OFFSETS
                },
            }
        s["types"] = types
        out[suite] = s
    return out


def deployable_gain(cfg: GainConfig, progress: Callable[[str], None] = print) -> dict[str, Any]:
    """Run the nested CV; write ``gain.json`` and ``gain.md`` under ``cfg.out``; return the summary."""
    t0 = time.perf_counter()
    groups, extra = load_all(cfg.labels), load_all(cfg.extra)
    groups = [g for g in groups if g.no_fix_rate is not None]
    if not groups:
        raise ValueError(f"no recovery groups with no-fix outcomes in {', '.join(map(str, cfg.labels))}")
    names = list(cfg.learners or DEFAULT_LEARNERS)
    table = learners()
    baseline = _baseline_no_fix(cfg.baseline)
    rows: list[dict[str, Any]] = []
    decisions = []
    with single_torch_thread():  # the float results depend on the thread count
        for k in range(cfg.outer_folds):
            test = [g for g in groups if outer_fold(g, cfg.outer_folds, cfg.seed) == k]
            test_keys = {g.key for g in test}
            train = [g for g in groups if g.key not in test_keys]
            extra_train = [g for g in extra if g.key not in test_keys]
            if not test or not train:
                continue
            progress(f"outer fold {k + 1}/{cfg.outer_folds}: {len(train)} training contexts, {len(test)} scored")
            _, decision, shipped = decide(
                train, extra_train, names, cfg.folds, cfg.holdout, cfg.seed, progress=lambda m: progress("  " + m)
            )
            constant = table["constant"].fit([*train, *extra_train], cfg.seed)
            fold_rows = score_fold(test, shipped, constant)
            for r in fold_rows:
                r["outer_fold"] = k
                if (b := baseline.get((r["suite"], r["instance"]))) is not None:
                    r["baseline_no-fix"] = b
            rows += fold_rows
            decisions.append({m: {"cv_choice": d["cv_choice"], "shipped": d["shipped"]} for m, d in decision.items()})
    summary = {
        "config": json.loads(json.dumps(dataclasses.asdict(cfg), default=str)),
        "policy_sha": sorted({g.policy_sha for g in groups}),
        "decisions": decisions,
        "summary": summarize(rows, cfg.resamples, cfg.seed),
        "rows": rows,
        "seconds": round(time.perf_counter() - t0, 1),
    }
    cfg.out.mkdir(parents=True, exist_ok=True)
    (cfg.out / "gain.json").write_text(json.dumps(summary, indent=1) + "\n")
    (cfg.out / "gain.md").write_text(gain_markdown(summary))
    return summary


def _baseline_no_fix(paths: Sequence[Path]) -> dict[tuple[str, str], float]:
    """(suite, instance) -> the baseline policy's no-fix rate over draws (mean over its contexts)."""
    per: dict[tuple[str, str], list[float]] = defaultdict(list)
    for g in load_all(paths):
        if g.no_fix_rate is not None:
            per[(g.suite, g.instance)].append(g.no_fix_rate)
    return {k: float(np.mean(v)) for k, v in per.items()}


def gain_markdown(summary: dict[str, Any]) -> str:
    """The gain table (points of expected success) and the per-type offset table."""
    c, sm = summary["config"], summary["summary"]
    pc = lambda x: "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:+.1f}"  # noqa: E731

    def g(d: dict[str, Any] | None) -> str:
        if not d or math.isnan(d["mean"]):
            return "-"
        return f"{100 * d['mean']:+.1f} [{100 * d['lo']:+.1f}, {100 * d['hi']:+.1f}]"

    picks = "; ".join(
        f"fold {k + 1}: " + ", ".join(f"{m} {d['shipped']}" for m, d in dec.items())
        for k, dec in enumerate(summary["decisions"])
    )
    lines = [
        f"Nested grouped CV: {c['outer_folds']} outer folds by (suite, task, init state); inside each, "
        f"`select-selector`'s procedure ({c['folds']}-fold CV over the floor's learners, {c['holdout']:.0%} of the "
        f"init states held out for the fall-back to the best constant). Labels {', '.join(c['labels'])}"
        + (f", extra {', '.join(c['extra'])}" if c["extra"] else "")
        + f"; {summary['seconds']:.0f} s. Gains in points of expected success over no-fix on the same contexts, "
        "95 % bootstrap over init states. Shipped per fold: " + picks + ".",
        "",
        "| suite | contexts | no-fix | b2ff-abstain | G_sel (b2ff-abstain − no-fix) | abstained | G_b2ff | "
        "G_const | LODO ceiling − no-fix | b2ff-abstain − baseline no-fix |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for suite, s in sm.items():
        lines.append(
            f"| {suite} | {s['contexts']} | {100 * s['no-fix']:.1f} | {100 * s['b2ff-abstain']:.1f} | "
            f"{g(s['G_b2ff-abstain'])} | {100 * s['abstained']:.0f}% | {g(s['G_b2ff'])} | {g(s['G_const'])} | "
            f"{g(s['G_lodo'])} | {g(s.get('G_vs_baseline'))} |"
        )
    lines += [
        "",
        "Each offset minus no-fix, per failure type (points; contexts):",
        "",
        "| suite | failure type | contexts | no-fix | " + " | ".join(f"Δ={o:+d}" for o in OFFSETS) + " |",
        "|---|---|---|---|" + "---|" * len(OFFSETS),
    ]
    for suite, s in sm.items():
        for t, d in s["types"].items():
            lines.append(
                f"| {suite} | {t} | {d['contexts']} | {100 * d['no-fix']:.1f} | "
                + " | ".join(pc(d["offsets"][str(o)]) for o in OFFSETS)
                + " |"
            )
    return "\n".join(lines) + "\n"
