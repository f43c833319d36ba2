"""``b2ff select-selector``: choose, check and ship the selector of ``b2ff`` and ``b2ff-abstain`` (issue 26).

1. Hold out 20 % of the train init states (by a hash of (suite, task, init state)): the ship-or-fall-back
   decision is made there, once, and nothing else looks at them.
2. k-fold cross-validation (k >= 5) over the rest, grouped by (suite, task, init state), so the draws of a
   context and the contexts of one init state never straddle folds. Each candidate learner is fitted on
   k - 1 folds (soft labels: success rates over draws) and scored on the last by expected success: the
   success rate over draws of the option it chooses, for ``b2ff`` (C_f) and ``b2ff-abstain`` (C_f + no-fix).
   ``--draw-from start`` contexts (``extra``) only ever train: they are neighbours of their source
   instance, held out or folded with it.
3. Per rule, the simplest learner (fewest parameters) within one standard error (over folds) of the best
   CV mean is chosen, refitted on the selection part and compared on the held-out init states with the
   best constant per suite (refitted alike). Below it, the constant is shipped and the rule says so.
4. The shipped model is refitted on every train group.

Writes ``<out>/cv.json`` and ``cv.md`` (every learner's CV mean and spread, Brier per suite, the decision)
and ``<out>/b2ff`` and ``<out>/b2ff-abstain`` (selector dirs the rules load).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Annotated, Any

import numpy as np

from b2ff_gym.flags import shown_default
from b2ff_policy.runs import single_torch_thread
from b2ff_policy.selector.config import SelectorConfig
from b2ff_policy.selector.data import Group, key_fraction, load_groups, split_by_init_state
from b2ff_policy.selector.linear import LinearConfig, LinearSelector, choose, fit_linear
from b2ff_policy.selector.scorers import AppCScorer
from b2ff_policy.selector.train import (
    FineTuneConfig,
    SelectorTrainConfig,
    WarmStartConfig,
    _plain,
    label_files,
    save_selector,
    train_seed,
)

MODES = {"b2ff": False, "b2ff-abstain": True}  # rule -> may it choose no-fix


@dataclasses.dataclass(frozen=True)
class AppCLearner:
    """The App. C model (``model.Selector``) with the no-fix token, soft labels, warm start (+ fine-tune),
    early stopping on an inner split of its training groups by init state."""

    width: int = 256
    step_hidden: int = 512
    blocks: int = 2
    dropout: float = 0.1
    weight_decay: float = 1e-4
    epochs: int = 20
    fine_tune: bool = True

    def fit(self, groups: Sequence[Group], seed: int) -> AppCScorer:

        dims = tuple(sorted({(g.suite, int(g.obs.shape[0])) for g in groups}))
        model = SelectorConfig(
            input_dims=dims,
            width=self.width,
            step_hidden=self.step_hidden,
            context_blocks=self.blocks,
            candidate_blocks=self.blocks,
            dropout=self.dropout,
            abstain_token=True,
        )
        cfg = SelectorTrainConfig(
            model=model,
            proxy_init=False,
            warm=WarmStartConfig(epochs=self.epochs, weight_decay=self.weight_decay),
            fine=FineTuneConfig(epochs=4, steps_per_epoch=100, weight_decay=self.weight_decay),
            fine_tune=self.fine_tune,
            abstain=True,
        )
        fit, inner = split_by_init_state([g for g in groups if g.no_fix_rate is not None], 0.2, seed + 7)
        best: dict[str, Any] = {"score": -1.0, "state": None}

        def keep(m: Any, metrics: dict[str, Any]) -> None:
            if metrics["val_top1"] > best["score"]:
                best.update(score=metrics["val_top1"], state=copy.deepcopy(m.state_dict()))

        with single_torch_thread():
            m, _ = train_seed(cfg, list(fit), list(inner), seed, on_epoch=keep)
            if best["state"] is not None:
                m.load_state_dict(best["state"])
        m.eval()
        return AppCScorer(m, model.offsets)


@dataclasses.dataclass(frozen=True)
class LinearLearner:
    cfg: LinearConfig

    def fit(self, groups: Sequence[Group], seed: int) -> LinearSelector:
        return fit_linear(self.cfg, groups)


def learners() -> dict[str, Any]:
    """The candidate learners of the floor (issue 26), simplest first."""
    out: dict[str, Any] = {}
    for m in (0.0, 0.05, 0.1):  # margin: b2ff-abstain recovers only for a gain this large
        tag = f",margin={m:g}" if m else ""
        out[f"constant{tag.replace(',', '(', 1) + ')' if m else ''}"] = LinearLearner(
            LinearConfig("constant", margin=m)
        )
        for l2 in (100.0, 10.0, 1.0):
            out[f"logistic(l2={l2:g}{tag})"] = LinearLearner(LinearConfig("logistic", l2=l2, margin=m))
            out[f"logistic-per-suite(l2={l2:g}{tag})"] = LinearLearner(
                LinearConfig("logistic", l2=l2, per_suite=True, margin=m)
            )
            out[f"uplift(l2={l2:g}{tag})"] = LinearLearner(LinearConfig("uplift", l2=l2, margin=m))
    out["appc-small"] = AppCLearner(width=64, step_hidden=128, blocks=1, dropout=0.3, weight_decay=1e-2)
    out["appc"] = AppCLearner()  # the App. C architecture as shipped (no stage-1 proxy init here)
    return out


def n_params(scorer: Any) -> int:
    """A learner's size, to order by simplicity."""
    if isinstance(scorer, LinearSelector):
        return int(sum(np.asarray(v).size for k, v in scorer.params.items() if not k.endswith(("mean", "std"))))
    return int(scorer.n_params)


def evaluate(scorer: Any, groups: Sequence[Group]) -> dict[str, Any]:
    """Expected success of each rule's choice (mean over groups of the chosen option's rate), no-fix's and
    the best option's, and the Brier score against the rates per suite (probability models only)."""
    gs = [g for g in groups if g.no_fix_rate is not None]
    out: dict[str, Any] = {"n": len(gs)}
    picks: dict[str, list[int]] = {m: [] for m in MODES}
    briers: dict[str, list[float]] = {}
    for g in gs:
        s = np.asarray(scorer.scores(g), np.float64)
        r = g.option_rates()
        for m, ab in MODES.items():
            picks[m].append(choose(s, ab))
        p = scorer.probs(g)
        if p is not None:
            briers.setdefault(g.suite, []).append(float(np.mean((p - r) ** 2)))
    for m in MODES:
        out[m] = (
            float(np.mean([g.option_rates()[i] for g, i in zip(gs, picks[m], strict=True)])) if gs else float("nan")
        )
        out[f"{m}_abstained"] = float(np.mean([i == len(g.candidates) for g, i in zip(gs, picks[m], strict=True)]))
    out["no-fix"] = float(np.mean([g.no_fix_rate for g in gs])) if gs else float("nan")
    out["brier"] = {s: float(np.mean(v)) for s, v in sorted(briers.items())}
    return out


def fold_of(g: Group, folds: int, seed: int) -> int:
    return min(folds - 1, int(key_fraction(g.key, seed + 1) * folds))


@dataclasses.dataclass(frozen=True)
class SelectConfig:
    """Choose the selectors of ``b2ff`` and ``b2ff-abstain`` by grouped CV, check them on held-out init
    states, ship. Reads collect-labels' default output; the leaderboard reads this one's (--out)."""

    labels: tuple[Path, ...] = (Path("runs/labels/train"),)  # collect-labels dirs (its default out), K >= 1 draws
    # --draw-from start label dirs: neighbouring contexts, training only
    extra: Annotated[tuple[Path, ...], shown_default("none")] = ()
    folds: int = 5  # CV folds, grouped by (suite, task, init state)
    holdout: float = 0.2  # of the train init states, for the ship-or-fall-back decision
    seed: int = 0  # seeds the folds, the held-out init states and the learners
    # learners to compare (names in selector/cv.py learners())
    learners: Annotated[tuple[str, ...], shown_default("every one")] = ()
    # the chosen selectors, one dir per rule (<out>/b2ff, <out>/b2ff-abstain), and cv.md / cv.json:
    # b2ff leaderboard reads it by default
    out: Path = Path("runs/selector_select")


def load_all(paths: Sequence[Path]) -> list[Group]:

    return load_groups(label_files(tuple(paths))) if paths else []


def cross_validate(
    groups: Sequence[Group],
    extra: Sequence[Group],
    names: Sequence[str],
    folds: int,
    seed: int,
    progress: Callable[[str], None] = print,
    train_filter: Callable[[list[Group]], list[Group]] | None = None,
) -> dict[str, Any]:
    """Per learner: per-fold results and the mean / standard error over folds of each rule's expected
    success. ``train_filter`` thins each fold's training groups (the scaling curve)."""
    table = learners()
    unknown = [n for n in names if n not in table]
    if unknown:
        raise ValueError(f"unknown learner(s) {unknown}; known: {', '.join(table)}")
    fold = {id(g): fold_of(g, folds, seed) for g in [*groups, *extra]}
    out: dict[str, Any] = {}
    for name in names:
        rows = []
        t0 = time.perf_counter()
        for k in range(folds):
            train = [g for g in [*groups, *extra] if fold[id(g)] != k]
            if train_filter is not None:
                train = train_filter(train)
            test = [g for g in groups if fold[id(g)] == k]
            scorer = table[name].fit(train, seed)
            rows.append({**evaluate(scorer, test), "params": n_params(scorer), "train_groups": len(train)})
        res = {
            "folds": rows,
            "params": int(np.median([r["params"] for r in rows])),
            "seconds": time.perf_counter() - t0,
        }
        for m in (*MODES, "no-fix"):
            filled = [r for r in rows if r["n"] > 0]  # a fold without test groups has no mean
            v = np.asarray([r[m] for r in filled])
            w = np.asarray([r["n"] for r in filled], float)
            res[m] = {
                "mean": float(np.average(v, weights=w)),
                "se": float(v.std(ddof=1) / np.sqrt(len(v))),
                "folds": v.tolist(),
            }
        suites = sorted({s for r in rows for s in r["brier"]})
        res["brier"] = {s: float(np.mean([r["brier"][s] for r in rows if s in r["brier"]])) for s in suites}
        out[name] = res
        progress(
            f"{name}: b2ff {res['b2ff']['mean']:.3f} ± {res['b2ff']['se']:.3f}, "
            f"b2ff-abstain {res['b2ff-abstain']['mean']:.3f} ± {res['b2ff-abstain']['se']:.3f}, "
            f"no-fix {res['no-fix']['mean']:.3f} ({res['seconds']:.0f} s)"
        )
    return out


def one_se_choice(cv: dict[str, Any], mode: str) -> str:
    """The simplest learner (fewest parameters) whose CV mean is within one SE of the best one's."""
    best = max(cv, key=lambda n: cv[n][mode]["mean"])
    bar = cv[best][mode]["mean"] - cv[best][mode]["se"]
    ok = [n for n in cv if cv[n][mode]["mean"] >= bar]
    return min(ok, key=lambda n: (cv[n]["params"], -cv[n][mode]["mean"]))


def decide(
    groups: Sequence[Group],
    extra: Sequence[Group],
    names: Sequence[str],
    folds: int,
    holdout: float,
    seed: int,
    progress: Callable[[str], None] = print,
) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any]]:
    """Steps 1-4 of the module docstring on ``groups`` (+ ``extra``, training only): (CV results, the
    decision per rule, the shipped scorer per rule refitted on every group). ``select-selector`` runs it on
    the train labels; the nested CV of the deployable gain (``selector.nested``) on each outer training part."""
    sel, held = split_by_init_state(groups, holdout, seed)
    held_keys = {g.key for g in held}
    extra_sel = [g for g in extra if g.key not in held_keys]
    progress(f"{len(groups)} groups ({len(sel)} for selection, {len(held)} held out), {len(extra)} extra")
    filled = {fold_of(g, folds, seed) for g in sel}
    if not held or len(filled) < 2:
        n_keys = len({g.key for g in groups})
        raise ValueError(
            f"{len(groups)} recovery contexts from {n_keys} (suite, task, init state) groups leave "
            f"{len({g.key for g in held})} held out (--holdout {holdout}) and {len(filled)} of {folds} CV folds "
            "with groups: the choice needs held-out init states and at least 2 filled folds. Collect labels on "
            "more instances (b2ff collect-labels --n), or lower --folds / raise --holdout"
        )
    cv = cross_validate(sel, extra_sel, names, folds, seed, progress)
    table = learners()
    decision: dict[str, Any] = {}
    shipped: dict[str, Any] = {}
    for mode in MODES:
        pick = one_se_choice(cv, mode)
        fitted = table[pick].fit([*sel, *extra_sel], seed)
        const = table["constant"].fit([*sel, *extra_sel], seed)
        e_pick, e_const = evaluate(fitted, held), evaluate(const, held)
        ship = pick if e_pick[mode] >= e_const[mode] else "constant"
        decision[mode] = {
            "cv_choice": pick,
            "held_out": {"choice": e_pick, "constant": e_const},
            "shipped": ship,
            "fell_back": ship != pick,
        }
        shipped[mode] = table[ship].fit([*groups, *extra], seed)
        progress(f"{mode}: CV chose {pick}; held out {e_pick[mode]:.3f} vs constant {e_const[mode]:.3f} -> ship {ship}")
    return cv, decision, shipped


def select_selector(cfg: SelectConfig) -> dict[str, Any]:
    """CV, the held-out decision, the shipped selectors; returns the summary written to cv.json."""
    t0 = time.perf_counter()
    groups, extra = load_all(cfg.labels), load_all(cfg.extra)
    if not groups:
        raise ValueError(f"no recovery groups in {', '.join(map(str, cfg.labels))}")
    names = list(cfg.learners) or list(learners())
    with single_torch_thread():  # the float results depend on the thread count
        cv, decision, shipped = decide(groups, extra, names, cfg.folds, cfg.holdout, cfg.seed)
    sel, held = split_by_init_state(groups, cfg.holdout, cfg.seed)  # decide()'s parts, for the lineage
    suites = sorted({g.suite for g in groups})
    shas = {s: sorted({g.policy_sha for g in groups if g.suite == s}) for s in suites}
    dims = [[s, int(next(g.obs.shape[0] for g in groups if g.suite == s))] for s in suites]
    lineage = {
        "label_files": [str(p) for p in cfg.labels],
        "extra": [str(p) for p in cfg.extra],
        "policy_sha": shas,
        "policy": {s: sorted({g.policy for g in groups if g.suite == s} - {""}) for s in suites},
        "groups": {"all": len(groups), "selection": len(sel), "held_out": len(held), "extra": len(extra)},
    }
    for mode, model in shipped.items():
        d = decision[mode]
        extra_meta = {
            "rule": mode,
            "model": {"input_dims": dims, "offsets": [-1, 0, 1, 2, 4]},
            "lineage": lineage,
            "decision": {k: v for k, v in d.items() if k != "held_out"},
            "note": (
                f"the CV choice ({d['cv_choice']}) was below the best constant per suite on the held-out init "
                "states: this selector is that constant"
                if d["fell_back"]
                else f"chosen by {cfg.folds}-fold grouped CV and checked on held-out init states"
            ),
        }
        if isinstance(model, LinearSelector):
            model.save(cfg.out / mode, extra_meta)
        else:
            _save_appc(model, cfg.out / mode, extra_meta)
    summary = {
        "config": json.loads(json.dumps(dataclasses.asdict(cfg), default=str)),
        "cv": cv,
        "decision": decision,
        "lineage": lineage,
        "seconds": round(time.perf_counter() - t0, 1),
    }
    cfg.out.mkdir(parents=True, exist_ok=True)
    (cfg.out / "cv.json").write_text(json.dumps(summary, indent=1) + "\n")
    (cfg.out / "cv.md").write_text(cv_markdown(summary))
    print((cfg.out / "cv.md").read_text())
    return summary


def _save_appc(scorer: AppCScorer, out: Path, meta: dict[str, Any]) -> None:

    m = {**meta, "format": "b2ff-selector/1", "model": _plain(scorer.model.cfg)}
    m["model"]["input_dims"] = [list(x) for x in scorer.model.cfg.input_dims]
    save_selector(scorer.model, m, out)


def cv_markdown(summary: dict[str, Any]) -> str:
    cv, dec = summary["cv"], summary["decision"]
    c = summary["config"]
    lines = [
        "# Selector choice by grouped cross-validation",
        "",
        f"{c['folds']}-fold CV grouped by (suite, task, init state) on the train groups left after holding out "
        f"{c['holdout']:.0%} of the init states ({summary['lineage']['groups']}). Expected success = the success "
        "rate over draws of the chosen option, mean over the fold's groups; ± one standard error over folds. "
        "Brier: mean squared error of the option scores against the rates (probability models).",
        "",
        "| learner | params | b2ff (C_f) | b2ff-abstain (C_f ∪ no-fix) | no-fix | Brier per suite |",
        "|---|---|---|---|---|---|",
    ]
    for n, r in cv.items():
        br = ", ".join(f"{s} {v:.3f}" for s, v in r["brier"].items()) or "—"
        lines.append(
            f"| {n} | {r['params']} | {100 * r['b2ff']['mean']:.1f} ± {100 * r['b2ff']['se']:.1f} | "
            f"{100 * r['b2ff-abstain']['mean']:.1f} ± {100 * r['b2ff-abstain']['se']:.1f} | "
            f"{100 * r['no-fix']['mean']:.1f} | {br} |"
        )
    lines += ["", "## The decision (held-out init states, once)", ""]
    for mode, d in dec.items():
        h = d["held_out"]
        lines.append(
            f"- **{mode}**: CV chose `{d['cv_choice']}` (simplest within one SE of the best); on the "
            f"{h['choice']['n']} held-out groups {100 * h['choice'][mode]:.1f} against the best constant's "
            f"{100 * h['constant'][mode]:.1f} (no-fix {100 * h['choice']['no-fix']:.1f}): shipped "
            f"`{d['shipped']}`{' (fell back to the constant)' if d['fell_back'] else ''}."
        )
    return "\n".join(lines) + "\n"
