"""``b2ff train-selector``: the selector's supervised warm start and one-step actor-critic fine-tuning
(paper App. D.4-D.5) on the counterfactual groups of ``b2ff collect-labels`` (``train`` split only).

Model selection uses a validation part of the train groups, split by instance (``val_fraction``): the
validation top-1 recovery success (the label of the highest-scoring candidate), averaged over the last
``select_last`` epochs of a stage because a few hundred groups give a noisy number. Every seed of
``seeds`` is trained; the one with the best averaged validation top-1 is saved (all seeds' numbers go
into ``config.json``). Deterministic for a seed (one torch thread by default).

Saved: ``<out>/model.safetensors`` (fp16) + ``<out>/config.json`` (architecture, lineage: label files,
policy fingerprints per suite, per-stage metrics per seed).
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from b2ff_policy.selector.config import SelectorConfig
from b2ff_policy.selector.data import batches, collate, load_groups, split_by_instance
from b2ff_policy.selector.proxy import ProxyConfig, load_trajectories, train_proxy

PRESETS = ("default", "debug")


@dataclasses.dataclass(frozen=True)
class WarmStartConfig:
    """Stage 3a: supervised warm start, L_sup = BCE + grouped (App. D.4)."""

    epochs: int = 20  # passes over the training groups
    lr: float = 3e-4  # AdamW
    weight_decay: float = 1e-4  # AdamW weight decay
    batch: int = 16  # groups
    clip: float = 1.0  # gradient norm
    lam_bce: float = 1.0  # weight of the per-candidate BCE in L_sup
    lam_group: float = 1.0  # weight of the grouped (softmax over C_f) term in L_sup


@dataclasses.dataclass(frozen=True)
class FineTuneConfig:
    """Stage 3b: one-step actor-critic, L_ft = L_Q + L_actor + lambda_BC L_BC (App. D.5)."""

    epochs: int = 8  # epochs of steps_per_epoch steps
    steps_per_epoch: int = 200  # optimiser steps per epoch
    lr: float = 1e-4  # AdamW, main parameters
    pair_lr_scale: float = 0.3  # the pair projector's lr multiplier; the step projector is frozen
    weight_decay: float = 1e-4  # AdamW weight decay
    batch: int = 16  # groups
    clip: float = 1.0  # gradient norm
    # the actor's entropy temperature; the paper learns alpha from 0.05 with no target entropy (minimising
    # L_actor over alpha alone grows it without bound): we keep alpha fixed at 0.05
    alpha: float = 0.05
    lam_bc: float = 0.5  # lambda_BC: weight of the behaviour-cloning term L_BC


@dataclasses.dataclass(frozen=True)
class SelectorTrainConfig:
    """Train the App. C selector (paper App. D) on ``b2ff collect-labels`` groups of the train split. Its stage 1
    encodes successful *state-based* demos (b2ff collect-demos) with the policy: an image-only VLA skips it
    (--no-proxy-init) or uses b2ff select-selector."""

    labels: tuple[Path, ...] = (Path("runs/labels/train"),)  # collect-labels output dirs (or .hdf5 files)
    policy: str = "reference"  # the policy whose encode features the labels hold (encodes the demos)
    # stage 1's successful trajectories: scripted demos, <dir>/<suite>.hdf5 (b2ff collect-demos)
    demos: tuple[Path, ...] = (Path("runs/demos_sampled"),)
    # stage 1 before 3a, on the demos (off: the projectors start from random weights; no demos needed)
    proxy_init: bool = True
    model: SelectorConfig = SelectorConfig(input_dims=())  # input_dims: filled from the groups' features
    proxy: ProxyConfig = ProxyConfig()
    warm: WarmStartConfig = WarmStartConfig()
    fine: FineTuneConfig = FineTuneConfig()
    fine_tune: bool = True  # run stage 3b after 3a
    # train on each option's success rate over draws (BCE on rates, the grouped objective on expected
    # success); off: draw 0's labels
    soft_labels: bool = True
    # b2ff-abstain: a sixth slot, no-fix, as a learned token labelled with the no-fix rate
    abstain: bool = False
    val_fraction: float = 0.2  # of the train groups' instances, for model selection
    seeds: tuple[int, ...] = (0, 1, 2)  # one model per seed; the best on validation is kept
    select_last: int = 3  # model selection: validation top-1 averaged over a stage's last epochs
    preset: str = "default"  # debug: 2 steps per stage (tests)
    threads: int = 1  # torch CPU threads (the float results depend on it)
    out: Path = Path("runs/selector")  # the selector dir (config.json + model.safetensors): --selector DIR

    def resolved(self) -> SelectorTrainConfig:
        if self.preset not in PRESETS:
            raise ValueError(f"preset {self.preset!r} is not one of {', '.join(PRESETS)}")
        if self.preset == "debug":
            return dataclasses.replace(
                self,
                proxy=dataclasses.replace(self.proxy, epochs=2, anchors_per_epoch=64, batch=32),
                warm=dataclasses.replace(self.warm, epochs=2),
                fine=dataclasses.replace(self.fine, epochs=2, steps_per_epoch=2),
            )
        return self


def label_files(paths: tuple[Path, ...], split: str = "train") -> list[Path]:
    """The ``oracle_<suite>_<split>.hdf5`` files of collect-labels dirs (a file path is taken as is)."""
    out: list[Path] = []
    for p in paths:
        p = Path(p)
        found = [p] if p.suffix == ".hdf5" else sorted(p.glob(f"oracle_*_{split}.hdf5"))
        if not found:
            raise FileNotFoundError(f"no oracle_*_{split}.hdf5 in {p}: run `b2ff collect-labels --split {split}`")
        out += found
    for f in out:
        if not f.name.endswith(f"_{split}.hdf5"):
            raise ValueError(f"{f} is not a {split!r} label file: the selector trains on train groups only")
    return out


def top1(model: Any, groups: list, batch: int = 64, abstain: bool = False) -> float:
    """Validation top-1 recovery success: the expected success over draws (the success rate; draw 0's
    label for a file of one draw) of each group's highest-scoring option."""
    import torch

    if not groups:
        return float("nan")
    hits = 0.0
    model.eval()
    with torch.no_grad():
        for bg in batches(groups, batch, None):
            b = collate(bg, soft=True, abstain=abstain)
            pick = model(b["suite"], b)["scores"].argmax(1)
            hits += float(b["labels"].gather(1, pick[:, None]).sum())
    return hits / len(groups)


def _step(model: Any, opt: Any, loss: Any, clip: float) -> None:
    import torch

    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_([p for g in opt.param_groups for p in g["params"]], clip)
    opt.step()


def train_seed(
    cfg: SelectorTrainConfig,
    train: list,
    val: list,
    seed: int,
    trajs: list | None = None,
    on_epoch: Any = None,
) -> tuple[Any, dict[str, Any]]:
    """Stages 1 (with ``trajs``), 3a and 3b for one seed; returns the final model and per-epoch metrics.
    ``on_epoch(model, metrics)`` after every epoch (early stopping keeps the best state there)."""
    import torch

    from b2ff_policy.selector.losses import fine_tune_loss, group_weights, warm_start_loss
    from b2ff_policy.selector.model import Selector

    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    model = Selector(cfg.model)
    soft, ab = cfg.soft_labels, cfg.abstain
    if ab:
        if not cfg.model.abstain_token:
            raise ValueError("abstain training needs a model with abstain_token")
        train = [g for g in train if g.no_fix_rate is not None]
    hist: dict[str, Any] = {"warm": [], "fine": []}
    if trajs:
        hist["proxy"] = train_proxy(model, trajs, cfg.proxy, seed)
    w = cfg.warm
    opt = torch.optim.AdamW(model.parameters(), lr=w.lr, weight_decay=w.weight_decay)
    for _ in tqdm(range(w.epochs), desc=f"seed {seed} warm start", unit="epoch", leave=False):
        model.train()
        losses = []
        for bg in batches(train, w.batch, rng):
            b = collate(bg, soft=soft, abstain=ab)
            out = model(b["suite"], b)
            loss = warm_start_loss(out["scores"], b["labels"], b["candidate_valid"], w.lam_bce, w.lam_group)
            _step(model, opt, loss, w.clip)
            losses.append(float(loss.detach()))
        hist["warm"].append({"loss": float(np.mean(losses)), "val_top1": top1(model, val, abstain=ab)})
        if on_epoch is not None:
            on_epoch(model, hist["warm"][-1])
    if cfg.fine_tune:
        f = cfg.fine
        for p in [*model.step_in.parameters(), *model.step_out.parameters()]:
            p.requires_grad_(False)  # the step projector is frozen in stage 3b (App. C.2)
        pair = list(model.pair.parameters())
        ids = (
            {id(p) for p in pair}
            | {id(p) for p in model.step_in.parameters()}
            | {id(p) for p in model.step_out.parameters()}
        )
        rest = [p for p in model.parameters() if id(p) not in ids]
        opt = torch.optim.AdamW(
            [{"params": rest, "lr": f.lr}, {"params": pair, "lr": f.lr * f.pair_lr_scale}],
            weight_decay=f.weight_decay,
        )
        by_suite: dict[str, list] = {}
        for g in train:
            by_suite.setdefault(g.suite, []).append(g)
        suites = sorted(by_suite)
        share = np.array([len(by_suite[s]) for s in suites], float) / len(train)
        for _ in tqdm(range(f.epochs), desc=f"seed {seed} fine-tune", unit="epoch", leave=False):
            model.train()
            parts: dict[str, list[float]] = {"loss": [], "critic": [], "actor": [], "bc": []}
            for _ in range(f.steps_per_epoch):
                gs = by_suite[suites[int(rng.choice(len(suites), p=share))]]
                pick = rng.choice(len(gs), size=min(f.batch, len(gs)), replace=False)
                b = collate([gs[i] for i in pick], soft=soft, abstain=ab)
                out = model(b["suite"], b)
                wf = group_weights(b["labels"], b["candidate_valid"], b["offsets"])
                ls = fine_tune_loss(out, b["labels"], b["candidate_valid"], wf, f.alpha, f.lam_bc)
                _step(model, opt, ls["loss"], f.clip)
                for k, v in ls.items():
                    parts[k].append(float(v.detach()))
            hist["fine"].append(
                {**{k: float(np.mean(v)) for k, v in parts.items()}, "val_top1": top1(model, val, abstain=ab)}
            )
            if on_epoch is not None:
                on_epoch(model, hist["fine"][-1])
    return model, hist


def _last(epochs: list[dict[str, Any]], k: int) -> float:
    vals = [e["val_top1"] for e in epochs[-k:]]
    return float(np.mean(vals)) if vals else float("nan")


def train_selector(cfg: SelectorTrainConfig) -> Path:
    """Train every seed, save the best by averaged validation top-1; returns the checkpoint dir."""
    import torch

    cfg = cfg.resolved()
    torch.set_num_threads(cfg.threads)
    files = label_files(cfg.labels)
    groups = load_groups(files)
    if not groups:
        raise ValueError(f"no recovery groups in {', '.join(map(str, files))}")
    dims = {}
    for g in groups:
        if dims.setdefault(g.suite, g.obs.shape[0]) != g.obs.shape[0]:
            raise ValueError(f"{g.suite} groups have feature dims {dims[g.suite]} and {g.obs.shape[0]}")
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, input_dims=tuple(sorted(dims.items()))))
    train, val = split_by_instance(groups, cfg.val_fraction, seed=0)  # one split for every seed: comparable
    t0 = time.perf_counter()
    trajs = None
    if cfg.proxy_init:
        trajs = load_trajectories(cfg.policy, cfg.demos, sorted(dims), cfg.proxy.demos_per_task)
        bad = {t.suite for t in trajs if t.feats.shape[1] != dims[t.suite]}
        if bad:
            raise ValueError(f"the demos' {cfg.policy} features do not match the labels' dims on {sorted(bad)}")
    runs = []
    for seed in cfg.seeds:
        model, hist = train_seed(cfg, train, val, seed, trajs)
        stage = "fine" if cfg.fine_tune else "warm"
        runs.append({"seed": seed, "model": model, "hist": hist, "score": _last(hist[stage], cfg.select_last)})
        print(f"seed {seed}: validation top-1 (mean of the last {cfg.select_last} epochs) {runs[-1]['score']:.3f}")
    best = max(runs, key=lambda r: (np.nan_to_num(r["score"], nan=-1.0), -r["seed"]))
    meta = {
        "format": "b2ff-selector/1",
        "model": _plain(cfg.model),
        "train": {k: v for k, v in _plain(cfg).items() if k != "model"},  # the model is "model" above
        "seed": best["seed"],
        "lineage": {
            "label_files": [str(f) for f in files],
            "demos": [str(d) for d in cfg.demos] if cfg.proxy_init else [],
            "trajectories": len(trajs or []),
            "policy_sha": {s: sorted({g.policy_sha for g in groups if g.suite == s}) for s in dims},
            "policy": {s: sorted({g.policy for g in groups if g.suite == s} - {""}) for s in dims},
            "groups": {"train": len(train), "val": len(val)},
            "val_instances": sorted({f"{g.suite}/{g.instance}" for g in val}),
        },
        "baselines_val": _baselines(val),
        "seeds": [{"seed": r["seed"], "val_top1_selected": r["score"], "epochs": r["hist"]} for r in runs],
        "seconds": round(time.perf_counter() - t0, 1),
    }
    return save_selector(best["model"], meta, cfg.out)


def _baselines(val: list) -> dict[str, float]:
    """Validation top-1 of fixed rules on the same groups (what the selector must beat), and the oracle."""
    if not val:
        return {}
    out = {"oracle": float(np.mean([g.labels.any() for g in val]))}
    for name, delta in (("fixed-previous", -1), ("fixed-current", 0), ("fixed-near", 1)):
        hits = []
        for g in val:
            d = np.abs(g.offsets - delta)
            i = len(d) - 1 - int(np.argmin(d[::-1]))  # the nearest offset, ties to the later one (rules._by_offset)
            hits.append(bool(g.labels[i]))
        out[name] = float(np.mean(hits))
    nf = [g.no_fix_success for g in val if g.no_fix_success is not None]
    if nf:
        out["no-fix"] = float(np.mean(nf))
    return out


def _plain(cfg: Any) -> Any:
    return json.loads(json.dumps(dataclasses.asdict(cfg), default=str))


def save_selector(model: Any, meta: dict[str, Any], out: Path) -> Path:
    """``model.safetensors`` (fp16 weights) + ``config.json``."""
    from safetensors.torch import save_file

    out.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().to("cpu").half().contiguous() for k, v in model.state_dict().items()}
    save_file(state, str(out / "model.safetensors"))
    (out / "config.json").write_text(json.dumps(meta, indent=1) + "\n")
    print(f"wrote {out}")
    return out


def load_selector(path: str | Path) -> tuple[Any, dict[str, Any]]:
    """(Selector in eval mode with float32 weights, its config.json)."""
    import torch
    from safetensors.torch import load_file

    from b2ff_policy.selector.model import Selector

    path = Path(path)
    if not (path / "config.json").exists():
        raise FileNotFoundError(f"no selector at {path} (config.json + model.safetensors)")
    meta = json.loads((path / "config.json").read_text())
    m = dict(meta["model"])
    m["input_dims"] = tuple((s, int(d)) for s, d in m["input_dims"])
    m["offsets"] = tuple(m["offsets"])
    model = Selector(SelectorConfig(**m))
    state = {k: v.to(torch.float32) for k, v in load_file(str(path / "model.safetensors")).items()}
    model.load_state_dict(state)
    return model.eval(), meta
