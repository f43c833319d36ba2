"""Do more contexts or more draws help the selector, and where does it flatten (issue 26, "more contexts")?

    python benchmarks/selector_scaling.py --labels runs/labels/train_draws runs/labels/train_more \
        --extra runs/labels/train_draws_start --publish

On the selection part of the train groups (the init states ``b2ff select-selector`` holds out are left
out here too), the same grouped k-fold CV as ``select-selector``, with each fold's training groups thinned:

1. **Scaling curve**: a share (by a hash of the init state) of the training contexts, at four or more
   sizes; CV expected success of ``b2ff`` and ``b2ff-abstain`` against the number of training groups.
2. **Draws against contexts at equal cost**: N contexts with K = 4 draws against 2N contexts with K = 2
   (the rates recomputed from the first draws, ``Group.with_draws``), N = half the fold's K >= 4 contexts.

Test folds are always scored with every draw they have. ``--draw-from start`` groups (``--extra``) train
only, in the curve; the draw comparison uses groups of noise after the trigger alone.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import tyro
from _publish import show  # benchmarks/_publish.py

from b2ff_policy.selector.cv import cross_validate, load_all
from b2ff_policy.selector.data import key_fraction, split_by_init_state

LEARNERS = ("constant", "constant(margin=0.05)", "logistic(l2=10)", "logistic-per-suite(l2=10)", "uplift(l2=10)")


@dataclasses.dataclass(frozen=True)
class Args:
    labels: tuple[Path, ...] = (Path("runs/labels/train_draws"),)  # collect-labels dirs, noise after the trigger
    extra: tuple[Path, ...] = ()  # --draw-from start dirs (training only)
    learners: tuple[str, ...] = LEARNERS
    shares: tuple[float, ...] = (0.25, 0.5, 0.75, 1.0)
    folds: int = 5
    holdout: float = 0.2  # as select-selector: these init states are left out
    seed: int = 0
    publish: bool = False  # append to benchmarks/results/selector_scaling.md


def _row(name: str, what: str, res: dict) -> str:
    n = np.mean([f["train_groups"] for f in res["folds"]])
    return (
        f"| {name} | {what} | {n:.0f} | {100 * res['b2ff']['mean']:.1f} ± {100 * res['b2ff']['se']:.1f} | "
        f"{100 * res['b2ff-abstain']['mean']:.1f} ± {100 * res['b2ff-abstain']['se']:.1f} | "
        f"{100 * res['no-fix']['mean']:.1f} |"
    )


def main(args: Args) -> None:
    groups = load_all(args.labels)
    extra = load_all(args.extra)
    sel, held = split_by_init_state(groups, args.holdout, args.seed)
    held_keys = {g.key for g in held}
    extra = [g for g in extra if g.key not in held_keys]
    head = (
        "| learner | training set | groups (mean per fold) | b2ff (C_f) | b2ff-abstain | no-fix |\n" + "|---" * 6 + "|"
    )
    per_suite = ", ".join(f"{s} {sum(g.suite == s for g in sel)}" for s in sorted({g.suite for g in sel}))
    lines = [
        f"{len(sel)} scored contexts ({per_suite}; "
        f"K: {sorted({g.draws for g in sel})}), {len(extra)} extra training contexts from the start, "
        f"{args.folds}-fold CV grouped by (suite, task, init state); expected success in %, ± one SE over folds.",
        "",
        "**Scaling curve** (a share of each fold's training contexts, by init state):",
        "",
        head,
    ]
    for name in args.learners:
        for share in args.shares:

            def thin(train: list, share: float = share) -> list:
                return [g for g in train if key_fraction(g.key, args.seed + 99) < share]

            res = cross_validate(sel, extra, [name], args.folds, args.seed, train_filter=thin)[name]
            lines.append(_row(name, f"{share:.0%} of contexts", res))
    lines += ["", "**Draws against contexts at equal cost** (N = half of each fold's K >= 4 contexts):", "", head]
    for name in args.learners:
        for label, k, mult in (("N contexts, K = 4", 4, 1), ("2N contexts, K = 2", 2, 2)):

            def pick(train: list, k: int = k, mult: int = mult) -> list:
                rich = sorted((g for g in train if g.draws >= 4), key=lambda g: key_fraction(g.key, 7))
                n = len(rich) // 2
                pool = sorted((g for g in train if g.draws >= k), key=lambda g: key_fraction(g.key, 7))
                return [g.with_draws(k) for g in pool[: n * mult]]

            res = cross_validate(sel, [], [name], args.folds, args.seed, train_filter=pick)[name]
            lines.append(_row(name, label, res))
    show("selector_scaling", "\n".join(lines), args.publish)


if __name__ == "__main__":
    main(tyro.cli(Args))
