"""The deployable gain of a policy's train labels (issue 39): ``b2ff-abstain`` as ``select-selector`` would
choose it, minus ``no-fix``, by nested grouped CV (``b2ff_policy.selector.nested``), beside G_const, each
offset per failure type and the LODO ceiling.

    python benchmarks/deployable_gain.py --labels runs/labels/train_draws [--extra runs/labels/train_draws_start] \
        [--baseline runs/labels/train_draws] --out runs/deployable_gain/reference --publish
    python benchmarks/deployable_gain.py --done --out runs/deployable_gain/reference --publish   # re-read a run

A label shard unpacks with ``python benchmarks/label_shards.py unpack train_draws --to runs/labels/train_draws``.
``--publish`` appends the table to ``benchmarks/results/deployable_gain.md``.
"""

from __future__ import annotations

import dataclasses
import json

import tyro
from _publish import show  # benchmarks/_publish.py

from b2ff_policy.selector.nested import GainConfig, deployable_gain, gain_markdown


@dataclasses.dataclass(frozen=True)
class Args:
    gain: tyro.conf.OmitArgPrefixes[GainConfig] = GainConfig()
    publish: bool = False  # append to benchmarks/results/deployable_gain.md
    done: bool = False  # --out is a finished run: print / publish its table without running again


def main(args: Args) -> None:
    if args.done:
        summary = json.loads((args.gain.out / "gain.json").read_text())
        text = gain_markdown(summary)
    else:
        text = gain_markdown(deployable_gain(args.gain))
    show("deployable_gain", text, args.publish)


if __name__ == "__main__":
    main(tyro.cli(Args))
