"""A trained selector's lineage as tables: the label mix it learned from, the learnable ceiling of that
label set (over its noise draws, ``benchmarks/label_ceiling.py``), stage 1's accuracies and each seed's
validation top-1 next to fixed rules on the same validation groups (train split only).

    python benchmarks/selector_report.py --selector b2ff_policy/checkpoints/selectors/reference \
        --labels runs/labels/train --publish
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import tyro
from _publish import show  # benchmarks/_publish.py
from label_ceiling import describe  # benchmarks/label_ceiling.py


@dataclasses.dataclass(frozen=True)
class Args:
    selector: Path = Path("b2ff_policy/checkpoints/selectors/reference")
    labels: Path = Path("runs/labels/train")  # the collect-labels dir (its labels.md is quoted)
    publish: bool = False  # append to benchmarks/results/selector_training.md


def main(args: Args) -> None:
    meta = json.loads((args.selector / "config.json").read_text())
    lines = []
    if (args.labels / "labels.md").exists():
        lines += [(args.labels / "labels.md").read_text().split("\n", 2)[2].strip(), ""]
    if sorted(args.labels.glob("oracle_*_train.hdf5")):
        lines += [
            "Learnable ceiling of these labels:",
            "",
            describe(args.labels, "train").split("\n", 1)[1].strip(),
            "",
        ]
    g = meta["lineage"]["groups"]
    lines += [
        f"Groups: {g['train']} train, {g['val']} validation (split by instance, "
        f"{len(meta['lineage']['val_instances'])} instances); stage-1 trajectories: "
        f"{meta['lineage'].get('trajectories', 0)}; {meta['seconds']} s for {len(meta['seeds'])} seeds.",
        "",
        "| seed | stage-1 gap acc. (test) | stage-1 TCN rank acc. (test) | val top-1, 3a | val top-1, 3b (selected) |",
        "|---|---|---|---|---|",
    ]
    k = meta["train"]["select_last"]
    for s in meta["seeds"]:
        ep = s["epochs"]
        px = ep.get("proxy", {}).get("test", {})
        warm = np.mean([e["val_top1"] for e in ep["warm"][-k:]])
        pxg = f"{100 * px['gap_acc']:.1f}" if px else "-"
        pxr = f"{100 * px['rank_acc']:.1f}" if px else "-"
        mark = " (shipped)" if s["seed"] == meta["seed"] else ""
        lines.append(f"| {s['seed']}{mark} | {pxg} | {pxr} | {100 * warm:.1f} | {100 * s['val_top1_selected']:.1f} |")
    sel = [s["val_top1_selected"] for s in meta["seeds"]]
    lines += [
        "",
        f"Seeds: mean {100 * np.mean(sel):.1f}, sd {100 * np.std(sel):.1f} (validation top-1, last {k} epochs).",
    ]
    lines += ["Same validation groups: " + ", ".join(f"{n} {100 * v:.1f}" for n, v in meta["baselines_val"].items())]
    text = "\n".join(lines)
    show("selector_training", text, args.publish)


if __name__ == "__main__":
    main(tyro.cli(Args))
