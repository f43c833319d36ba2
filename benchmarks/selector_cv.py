"""The selector choice of issue 26 as a results file: ``b2ff select-selector`` (grouped k-fold CV over the
train groups, the held-out init states' ship-or-fall-back decision), every learner's CV mean and spread.

    python benchmarks/selector_cv.py --labels runs/labels/train_draws --extra runs/labels/train_draws_start \
        --out runs/selector_select --publish [--ship]

``--publish`` appends ``cv.md`` to ``benchmarks/results/selector_cv.md``; ``--ship`` copies the chosen
selectors to ``b2ff_policy/checkpoints/selectors/reference`` (``b2ff``) and ``reference-abstain``
(``b2ff-abstain``), where the rules find them. ``--done`` publishes (and ships) a finished
``select-selector`` out dir instead of running it again.
"""

from __future__ import annotations

import dataclasses
import json
import shutil

import tyro
from _publish import show  # benchmarks/_publish.py

from b2ff_policy.selector.cv import SelectConfig, select_selector
from b2ff_policy.selector.rule import SHIPPED, SHIPPED_ABSTAIN


@dataclasses.dataclass(frozen=True)
class Args:
    select: SelectConfig = SelectConfig()
    publish: bool = False  # append to benchmarks/results/selector_cv.md
    ship: bool = False  # copy the chosen selectors into b2ff_policy/checkpoints/selectors/
    done: bool = False  # --select.out is a finished run: publish / ship it without running again


def main(args: Args) -> None:
    if args.done:
        summary = json.loads((args.select.out / "cv.json").read_text())
    else:
        summary = select_selector(args.select)
    text = (args.select.out / "cv.md").read_text().split("\n", 2)[2]  # without its title
    c = summary["config"]
    text += (
        f"\nLabels {', '.join(c['labels'])}, extra {', '.join(c['extra']) or 'none'}; "
        f"{summary['seconds']} s on 1 torch thread.\n"
    )
    if args.ship:
        for mode, dest in (("b2ff", SHIPPED), ("b2ff-abstain", SHIPPED_ABSTAIN)):
            shutil.rmtree(dest, ignore_errors=True)
            shutil.copytree(args.select.out / mode, dest)
            print(f"shipped {args.select.out / mode} -> {dest}")
        text += "\nShipped as `b2ff_policy/checkpoints/selectors/reference` and `reference-abstain`.\n"
    show("selector_cv", text, args.publish)


if __name__ == "__main__":
    main(tyro.cli(Args))
