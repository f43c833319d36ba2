"""Which selector to ship, chosen on the train split's validation groups only (paper App. D; issue:
one selector shared by the suites vs one per suite; a learned offset embedding or not).

    python benchmarks/selector_variants.py --labels runs/labels/train --demos runs/demos_sampled --publish

Trains every variant with ``b2ff train-selector``'s code for each seed (a variant whose
``<out>/<variant>/config.json`` exists is read back, so variants can run in parallel processes with
``--variants`` and be tabled together afterwards) and reads its validation top-1
(averaged over the last epochs of each stage) from the saved ``config.json``; per-suite selectors
are trained on one suite's groups each and their validation groups pooled. Prints mean and spread
over seeds, next to fixed rules and the oracle on the same validation groups.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import tyro
from _publish import show  # benchmarks/_publish.py


@dataclasses.dataclass(frozen=True)
class Args:
    labels: tuple[Path, ...] = (Path("runs/labels/train"),)
    demos: tuple[Path, ...] = (Path("runs/demos_sampled"),)
    seeds: tuple[int, ...] = (0, 1, 2)
    variants: tuple[str, ...] = ("shared", "shared+offsets", "per-suite")
    proxy_init: bool = True
    threads: int = 1  # torch CPU threads per training process
    out: Path = Path("runs/bench/selector_variants")
    publish: bool = False  # append the table to benchmarks/results/selector_variants.md


def _train(args: Args, name: str, files: list[Path], offsets: bool) -> dict:
    from b2ff_policy.selector.config import SelectorConfig
    from b2ff_policy.selector.train import SelectorTrainConfig, train_selector

    done = args.out / name / "config.json"
    if done.exists():  # resumable: a variant already trained is read back (with its own seeds), not retrained
        meta = json.loads(done.read_text())
        if meta["model"]["offset_embedding"] != offsets:
            raise SystemExit(f"{done} was trained with another offset setting; remove it or pick another --out")
        print(f"{name}: read back from {done} (seeds {meta['train']['seeds']})")
        return meta
    cfg = SelectorTrainConfig(
        labels=tuple(files),
        demos=args.demos,
        proxy_init=args.proxy_init,
        model=SelectorConfig(input_dims=(), offset_embedding=offsets),
        seeds=args.seeds,
        threads=args.threads,
        out=args.out / name,
    )
    return json.loads((train_selector(cfg) / "config.json").read_text())


def main(args: Args) -> None:
    from b2ff_policy.selector.train import label_files

    files = label_files(args.labels)
    res: dict[str, dict] = {}
    for v in args.variants:
        if v == "per-suite":
            metas = [_train(args, f"per-suite/{f.stem}", [f], False) for f in files]
            n_val = sum(m["lineage"]["groups"]["val"] for m in metas)
            per_seed = [  # pooled over suites, weighted by their validation groups
                sum(m["seeds"][k]["val_top1_selected"] * m["lineage"]["groups"]["val"] for m in metas) / n_val
                for k in range(min(len(m["seeds"]) for m in metas))
            ]
            base = {}
        else:
            meta = _train(args, v, files, v.endswith("offsets"))
            n_val, per_seed, base = (
                meta["lineage"]["groups"]["val"],
                [s["val_top1_selected"] for s in meta["seeds"]],
                meta["baselines_val"],
            )
        res[v] = {
            "val_groups": n_val,
            "seeds": len(per_seed),
            "per_seed": per_seed,
            "mean": float(np.mean(per_seed)),
            "sd": float(np.std(per_seed)),
        }
        if base:
            res["_baselines"] = base
    lines = ["| variant | validation groups | seeds | top-1 per seed | mean | sd |", "|---|---|---|---|---|---|"]
    for v in args.variants:
        r = res[v]
        seeds = ", ".join(f"{100 * x:.1f}" for x in r["per_seed"])
        stat = f"{100 * r['mean']:.1f} | {100 * r['sd']:.1f}"
        lines.append(f"| {v} | {r['val_groups']} | {r['seeds']} | {seeds} | {stat} |")
    if "_baselines" in res:
        lines += [
            "",
            "Same validation groups: " + ", ".join(f"{k} {100 * x:.1f}" for k, x in res["_baselines"].items()),
        ]
    text = "\n".join(lines)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "variants.json").write_text(json.dumps(res, indent=1) + "\n")
    show("selector_variants", text, args.publish)


if __name__ == "__main__":
    main(tyro.cli(Args))
