"""``b2ff train-policy``: train the reference foresight policy of one suite from its demos.

    b2ff train-policy --suite Object                      # runs/policy/Object/ (safetensors + JSON)
    b2ff train-policy --suite Object --preset debug       # 2 steps, seconds: a smoke test

Deterministic for a seed (CPU). The checkpoint is ``model.safetensors`` (weights and normalisation)
plus ``config.json`` (model sizes, feature layout, the suite's instructions, training config and
final losses); never pickle.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Annotated, Any

import h5py
import numpy as np
from tqdm import tqdm

from b2ff_gym.flags import shown_default
from b2ff_gym.suites import get_suite, num_tasks, suite_max_counts, task_meta
from b2ff_policy.reference.data import concat_demos, familiar_rows, load_suite_demos
from b2ff_policy.reference.features import ACTION_FEATURES, FeatureSpec, world_xy_masks
from b2ff_policy.reference.policy import checkpoint_fingerprint

PRESETS = ("default", "debug")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Train one suite's reference policy."""

    suite: str = "Object"  # Object, Spatial, Goal or Long
    preset: str = "default"  # "debug": 2 steps, tiny batch (CI smoke test)
    demos: Path = Path("runs/demos_sampled")  # where <suite>.hdf5 from `b2ff collect-demos` lives (its default)
    # more demo dirs holding <suite>.hdf5 in the same layout, trained on beside `demos` (e.g. the
    # expert-takeover demos of `b2ff collect-takeovers`)
    extra_demos: Annotated[tuple[Path, ...], shown_default("none")] = ()
    # share of each batch drawn from `extra_demos` (rows uniform within each part); None: every row of
    # every demo file equally likely (takeover demos are short, so they would be a few % of the batches)
    extra_share: float | None = None
    out: Path | None = None  # checkpoint dir (default: runs/policy/<suite>)
    steps: int = 10000  # optimiser steps
    batch: int = 256  # samples per step
    lr: float = 1e-3  # AdamW peak learning rate (cosine decay to 0)
    weight_decay: float = 1e-4  # AdamW weight decay
    hindsight_k: int = 1  # action-head goals x_{t+kL}, k uniform in 1..K (1: the next chunk only)
    # action-head goals perturbed by N(0, (goal_noise * sd)^2) per feature (sd: the features' spread), so
    # the head learns to steer toward goals it did not come from (a held milestone from an off-trajectory state)
    goal_noise: float = 0.0
    # fine-tune: start every member from this checkpoint's weights (same suite, architecture and member
    # count; its normalisation kept) instead of from scratch; use a lower --lr
    init: Path | None = None
    # both | absolute | relative (features.py) | task (task_centric.py): what the action head reads
    action_features: str = "both"
    shift_xy: float = 0.0  # translation augmentation (m): scene moved by U(+-shift_xy) in x, y per sample
    # B2FF-aware training (shapes the action generator for B2FF; report it apart): the action head learns
    # only from goals within tau of a nominal demo state of the task
    familiar_goals: bool = False
    familiar_quantile: float = 0.9  # tau: this quantile of the nominal demos' one-chunk displacements
    # a floor on the features' normalisation sd (0: only constant features are left at sd 1). Features that
    # barely move in the demos (a basket's pose: sd ~1e-6) otherwise scale any later change by up to 1e6 in
    # the action head's input and in encode(); e.g. 0.01 = 1 cm / 0.01 of a rotation column
    sd_floor: float = 0.0
    hidden: int = 256  # MLP width
    depth: int = 3  # hidden layers per head
    chunk_length: int = 10  # L
    seed: int = 0  # seeds the weights, batches and augmentation (member k: seed + k)
    # ensemble size: members trained on the same data with seeds seed, seed+1, ...; the policy averages
    # their foresight and action outputs (member 0 is exactly the members=1 checkpoint)
    members: int = 1
    threads: int = 2  # torch CPU threads

    def resolved(self) -> TrainConfig:
        if self.preset not in PRESETS:
            raise ValueError(f"preset {self.preset!r} is not one of {', '.join(PRESETS)}")
        from b2ff_policy.reference.task_centric import TASK

        if self.action_features not in (*ACTION_FEATURES, TASK):
            allowed = ", ".join((*ACTION_FEATURES, TASK))
            raise ValueError(f"action_features {self.action_features!r} is not one of {allowed}")
        if self.action_features == TASK and (self.members != 1 or self.init is not None):
            raise ValueError("action_features 'task' trains one net from scratch: drop --members / --init")
        if self.hindsight_k < 1:
            raise ValueError(f"hindsight_k must be >= 1, not {self.hindsight_k}")
        if not self.goal_noise >= 0:
            raise ValueError(f"goal_noise must be >= 0, not {self.goal_noise}")
        if self.extra_share is not None and not (0.0 <= self.extra_share <= 1.0 and self.extra_demos):
            raise ValueError(f"extra_share must be in [0, 1] and needs extra_demos, not {self.extra_share}")
        if self.members < 1:
            raise ValueError(f"members must be >= 1, not {self.members}")
        if not self.sd_floor >= 0:
            raise ValueError(f"sd_floor must be >= 0, not {self.sd_floor}")
        if not 0.0 < self.familiar_quantile <= 1.0:
            raise ValueError(f"familiar_quantile must be in (0, 1], not {self.familiar_quantile}")
        if not self.shift_xy >= 0:
            raise ValueError(f"shift_xy must be >= 0, not {self.shift_xy}")
        cfg = self
        if self.preset == "debug":
            cfg = dataclasses.replace(cfg, steps=2, batch=32, hidden=32, depth=1)
        if cfg.out is None:
            cfg = dataclasses.replace(cfg, out=Path("runs/policy") / get_suite(cfg.suite).name)
        return cfg


def suite_layout(suite: str) -> tuple[Any, dict[int, tuple[int, int]], list[str]]:
    """(FeatureSpec, per-task (n_objects, n_joints), instructions by task id) of a suite."""
    name = get_suite(suite).name
    n_slots, n_joints = suite_max_counts(name)
    counts, instr = {}, []
    for t in range(num_tasks(name)):
        m = task_meta(name, t)
        counts[t] = (len(m["objects"]), len(m["articulation_joints"]))
        instr.append(m["instruction"])
    return FeatureSpec(n_slots, n_joints), counts, instr


def demo_source(path: Path) -> dict[str, Any]:
    """Provenance of one demo file for a checkpoint's config.json: where its start states came from and,
    for takeover demos, which policy version (fingerprint) drove the rollouts."""
    with h5py.File(path, "r") as f:
        a = f["data"].attrs
        src: dict[str, Any] = {"path": str(path), "placements": str(a.get("placements", "init-states"))}
        src["demos"] = len(f["data"])
        for k in ("checkpoint", "checkpoint_sha"):
            if k in a:
                src[k] = str(a[k])
    return src


def train_policy(cfg: TrainConfig) -> Path:
    """Train and write the checkpoint; returns its directory."""
    import torch
    from safetensors.torch import save_file

    from b2ff_policy.reference.model import EnsembleNet, ModelConfig

    cfg = cfg.resolved()
    assert cfg.out is not None
    name = get_suite(cfg.suite).name
    spec, counts, instructions = suite_layout(name)
    parts = [load_suite_demos(d / f"{name}.hdf5", spec, counts) for d in (cfg.demos, *cfg.extra_demos)]
    shares = None
    if cfg.extra_share is not None:  # the extra share split over the extra parts by their rows
        n_extra = sum(len(p.x) for p in parts[1:])
        shares = [1.0 - cfg.extra_share] + [cfg.extra_share * len(p.x) / n_extra for p in parts[1:]]
    for p in parts[1:]:  # takeover demos start from the policy's own failures: not nominal
        p.nominal = np.zeros(len(p.x), bool)
    data = concat_demos(parts, shares)
    torch.set_num_threads(cfg.threads)
    from b2ff_policy.reference.task_centric import TASK, TaskModelConfig, suite_task_slots

    sizes = {
        "feature_dim": spec.dim,
        "n_tasks": len(instructions),
        "chunk_length": cfg.chunk_length,
        "hidden": cfg.hidden,
        "depth": cfg.depth,
        "n_slots": spec.n_slots,
        "action_features": cfg.action_features,
        "members": cfg.members,
    }
    if cfg.action_features == TASK:  # the task-centric action head (issue 39, lever 1)
        mcfg: Any = TaskModelConfig(**sizes, task_slots=suite_task_slots(name, len(instructions)))
    else:
        mcfg = ModelConfig(**sizes)

    xy_masks = np.stack([world_xy_masks(spec, counts[t][0]) for t in range(len(instructions))])
    t0 = time.perf_counter()
    norm = _normalisation(data, cfg.chunk_length)
    if cfg.sd_floor > 0:
        norm["sd"] = norm["sd"].clamp(min=cfg.sd_floor)
    familiar = None
    if cfg.familiar_goals:
        data.familiar, tau = familiar_rows(data, norm["sd"].numpy(), cfg.chunk_length, cfg.familiar_quantile)
        familiar = {
            "tau": tau,
            "rows_familiar": float(data.familiar.mean()),
            "rows_nominal": float(data.nominal.mean()),
        }
        print(f"familiar goals: tau {tau:.3f}, {100 * familiar['rows_familiar']:.1f}% of rows familiar")
    starts = _init_states(cfg.init, name, mcfg) if cfg.init is not None else [None] * cfg.members
    nets, member_losses = [], []
    for k in range(cfg.members):
        desc = f"train {name}" + (f" [{k + 1}/{cfg.members}]" if cfg.members > 1 else "")
        net, losses = _fit(mcfg, data, norm, cfg, cfg.seed + k, xy_masks, desc, init=starts[k])
        nets.append(net)
        member_losses.append(losses)
    if cfg.members == 1:
        state = nets[0].state_dict()
    else:
        ens = EnsembleNet(mcfg)
        for m, net in zip(ens.members, nets, strict=True):
            m.load_state_dict(net.state_dict())
        state = ens.state_dict()
    losses = {k: float(np.mean([m[k] for m in member_losses])) for k in member_losses[0]}
    cfg.out.mkdir(parents=True, exist_ok=True)
    save_file({k: v.contiguous() for k, v in state.items()}, str(cfg.out / "model.safetensors"))
    meta = {
        "format": "b2ff-reference-policy/1",
        "suite": name,
        "model": dataclasses.asdict(mcfg),
        "features": dataclasses.asdict(spec),
        "task_counts": {str(t): list(c) for t, c in counts.items()},
        "instructions": instructions,
        "train": json.loads(json.dumps(dataclasses.asdict(cfg), default=str)),
        "data": {
            "demos": data.n_demos,
            "steps": int(len(data.x)),
            "placements": data.placements,
            "sources": [demo_source(d / f"{name}.hdf5") for d in (cfg.demos, *cfg.extra_demos)],
        },
        **({"init_fingerprint": checkpoint_fingerprint(cfg.init)} if cfg.init is not None else {}),
        **({"familiar_goals": familiar} if familiar is not None else {}),
        "final_losses": losses,  # the members' mean
        **({"member_final_losses": member_losses} if cfg.members > 1 else {}),
        "train_seconds": round(time.perf_counter() - t0, 1),
    }
    (cfg.out / "config.json").write_text(json.dumps(meta, indent=1) + "\n")
    print(f"{cfg.out}: {data.n_demos} demos, {cfg.steps} steps in {meta['train_seconds']} s, losses {losses}")
    return cfg.out


def _init_states(path: Path, suite: str, mcfg: Any) -> list[dict[str, Any]]:
    """Each member's weights in the checkpoint at ``path``, checked to fit ``mcfg`` (a clear error if not)."""
    from safetensors.torch import load_file

    meta = json.loads((Path(path) / "config.json").read_text())
    if meta.get("suite") != suite:
        raise ValueError(f"--init {path} is a {meta.get('suite')} checkpoint, not {suite}")
    have, want = dict(meta["model"]), dataclasses.asdict(mcfg)
    diff = sorted(k for k in want if k != "dropout" and have.get(k) != want[k])
    if diff:
        said = ", ".join(f"{k}: {have.get(k)} there, {want[k]} here" for k in diff)
        raise ValueError(f"--init {path} has another architecture ({said})")
    state = load_file(str(Path(path) / "model.safetensors"))
    if mcfg.members == 1:
        return [state]
    return [
        {n[len(f"members.{k}.") :]: v for n, v in state.items() if n.startswith(f"members.{k}.")}
        for k in range(mcfg.members)
    ]


def _normalisation(data: Any, chunk_length: int) -> dict[str, Any]:
    """ForesightNet's buffers from the data: feature mean / sd and the sd of the change one chunk ahead
    (a constant feature keeps sd 1). The same for every ensemble member."""
    import torch

    x = torch.from_numpy(data.x)
    sd = x.std(0)
    nxt = data.x[np.minimum(np.arange(len(data.x)) + chunk_length, data.end - 1)]
    dsd = torch.from_numpy(nxt - data.x).std(0)
    return {
        "mu": x.mean(0),
        "sd": torch.where(sd > 1e-6, sd, torch.ones_like(sd)),
        "dsd": torch.where(dsd > 1e-6, dsd, torch.ones_like(dsd)),
    }


def _fit(
    mcfg: Any,
    data: Any,
    norm: dict[str, Any],
    cfg: TrainConfig,
    seed: int,
    xy_masks: Any,
    desc: str,
    init: dict[str, Any] | None = None,
) -> tuple[Any, dict]:
    """Train one ForesightNet on ``data`` (normalisation ``norm``) from ``seed``, or from the weights
    ``init`` (fine-tuning: their normalisation kept). Returns (net, final losses)."""
    import torch

    from b2ff_policy.reference.model import ForesightNet
    from b2ff_policy.reference.task_centric import TASK, TaskCentricNet

    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    net = TaskCentricNet(mcfg) if mcfg.action_features == TASK else ForesightNet(mcfg)
    if init is not None:
        net.load_state_dict(init)
    else:
        for k, v in norm.items():
            getattr(net, k).copy_(v)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 0.5 * (1 + np.cos(np.pi * min(s, cfg.steps) / cfg.steps)))
    bar = tqdm(range(cfg.steps), desc=desc, unit="step", disable=cfg.steps < 50)
    losses: dict[str, float] = {}
    for step in bar:
        b = {
            k: torch.from_numpy(v)
            for k, v in data.sample(rng, cfg.batch, cfg.chunk_length, cfg.hindsight_k, cfg.shift_xy, xy_masks).items()
        }
        if cfg.goal_noise > 0:  # torch's generator (seeded above): the rng's batches stay those of goal_noise=0
            b["goal"] = b["goal"] + torch.randn(b["goal"].shape) * (cfg.goal_noise * net.sd)
        pred_next = net.future(b["x"], b["task"])
        l_fut = (((pred_next - b["next"]) / net.dsd) ** 2).mean()
        if "weight" in b:  # familiar goals: unfamiliar goals weigh 0 in the action loss
            per = ((net.actions(b["x"], b["goal"], b["task"]) - b["actions"]) ** 2).mean((1, 2))
            l_act = (per * b["weight"]).sum() / b["weight"].sum().clamp(min=1.0)
        else:
            l_act = ((net.actions(b["x"], b["goal"], b["task"]) - b["actions"]) ** 2).mean()
        loss = l_fut + l_act
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        if step % 50 == 0 or step == cfg.steps - 1:
            losses = {"foresight": l_fut.item(), "action": l_act.item()}
            bar.set_postfix(fut=f"{losses['foresight']:.4f}", act=f"{losses['action']:.4f}")
    return net, losses
