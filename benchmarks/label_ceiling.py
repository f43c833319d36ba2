"""How much of the oracle's headroom is real: the learnable ceiling of label sets over noise draws
(``b2ff collect-labels --draws K``), per suite (``b2ff_policy.selector.ceiling``).

    b2ff collect-labels --suites Object Spatial Goal Long --n 40 --draws 4 --out runs/labels/train_draws
    b2ff collect-labels --suites Object Spatial Goal Long --n 20 --draws 4 --draw-from start \
        --out runs/labels/train_draws_start
    python benchmarks/label_ceiling.py --labels runs/labels/train_draws runs/labels/train_draws_start --publish

Per label dir one table: contexts, K, the share of (context, option) outcomes that flip between draws
(options: C_f and no-fix), no-fix and each offset of Delta in expectation, both oracles (draw 0, the
paper's; and per draw, averaged) and both ceiling estimates (leave-one-draw-out, biased low; plug-in
max of means, biased high) over C_f and over C_f ∪ {no-fix}. A ``--draw-from start`` dir stacks the
neighbouring contexts of one source instance, so its leave-one-out ceiling is the best candidate of
the neighbours scored on the held-out context. Appends to ``benchmarks/results/label_ceiling.md``.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import tyro
from _publish import show  # benchmarks/_publish.py

from b2ff_policy.selector.ceiling import ceiling_markdown, label_ceiling


@dataclasses.dataclass(frozen=True)
class Args:
    labels: tuple[Path, ...] = (Path("runs/labels/train_draws"),)  # collect-labels out dirs
    split: str = "train"
    publish: bool = False  # append to benchmarks/results/label_ceiling.md


def describe(d: Path, split: str) -> str:
    """One label dir's ceiling table, headed by how its draws were made and its wall time."""
    files = sorted(d.glob(f"oracle_*_{split}.hdf5"))
    if not files:
        raise FileNotFoundError(f"no oracle_*_{split}.hdf5 in {d}: run `b2ff collect-labels --draws K --out {d}`")
    board = json.loads((d / "leaderboard.json").read_text()) if (d / "leaderboard.json").exists() else {}
    noise = board.get("draw_noise", {})
    where = "from the start (each draw a context)" if noise.get("from") == "start" else "after the trigger"
    head = (
        f"### `{d.name}`: K = {board.get('draws', '?')} draws, N(0, {noise.get('sigma', '?')}²) action noise "
        f"{where}; instances {board.get('instances', '?')}; machine "
        + ", ".join(f"{m['cpu']} ({m['simd']})" for m in board.get("machines", []))
    )
    if board.get("ran_instances"):  # the run that wrote this report ran episodes (not a report-only resume)
        head += f"; {board['wall_seconds']} s wall for {board['ran_instances']} instances"
    text = ceiling_markdown(label_ceiling(files), title=head)
    md = (d / "leaderboard.md").read_text() if (d / "leaderboard.md").exists() else ""
    if "## Over" in md:  # the run's board over draws (over rated instances, not only contexts)
        section = md[md.index("## Over") : md.index("Per failure type")].strip().split("\n", 1)[1]
        note = "The run's board over draws (rated instances; where the trigger never fired, the episode)"
        text += f"\n{note}:\n{section}"
    return text


def main(args: Args) -> None:
    text = "\n".join(describe(d, args.split) for d in args.labels)
    show("label_ceiling", text, args.publish)


if __name__ == "__main__":
    main(tyro.cli(Args))
