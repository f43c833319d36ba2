"""Stage 1, proxy temporal initialization (paper App. D.2): the step and pair projectors learn task
progress from successful trajectories before any recovery label is seen.

Trajectories are scripted demos (``b2ff collect-demos``, one ``<suite>.hdf5`` per suite), encoded by the
frozen policy (``encode`` of each step's observation). Pairs (a, b) of one trajectory have the chunk gap
ceil(|b - a| / L), in five buckets [1, 2], [3, 4], [5, 8], [9, 16], > 16 (no gap-0 pairs), sampled
stratified over the buckets; a gap head on g_pair([s_a; s_b]) classifies the bucket. Triplets: a
positive within one chunk of the anchor, a negative more than ten chunks away on the same trajectory
(trajectories too short for one give no triplet); TCN loss with cosine distance and margin 0.2.
L_proxy = L_TCN + 0.3 L_gap; 50 epochs, AdamW 1e-3, cosine schedule; 80/10/10 split by trajectory.
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from b2ff_gym.suites import get_suite
from b2ff_policy.policies import make_policy
from b2ff_policy.protocol import reset_policy

BUCKETS = ((1, 2), (3, 4), (5, 8), (9, 16), (17, None))  # chunk-gap buckets (App. D.2)


@dataclasses.dataclass(frozen=True)
class ProxyConfig:
    """Stage 1 (App. D.2)."""

    epochs: int = 50  # passes over the sampled anchors
    lr: float = 1e-3  # AdamW, cosine annealing to 0
    weight_decay: float = 1e-4  # AdamW weight decay
    batch: int = 256  # anchors per step
    margin: float = 0.2  # alpha of the TCN triplet loss
    beta_gap: float = 0.3  # weight of the gap cross-entropy
    chunk: int = 10  # L: steps per decision chunk
    negative_chunks: int = 10  # a negative is more than this many chunks from the anchor
    anchors_per_epoch: int = 4096  # sampled anchors per epoch (over all training trajectories)
    demos_per_task: int | None = None  # cap per (suite, task) (None: every demo)


@dataclasses.dataclass(frozen=True)
class Trajectory:
    suite: str
    key: str  # "<suite>/<demo key>": the unit of the 80/10/10 split
    feats: NDArray[np.float32]  # (T, D) encode of each step's observation


def gap_bucket(gap: NDArray[np.int64]) -> NDArray[np.int64]:
    """Bucket index 0..4 of chunk gaps >= 1."""
    edges = np.array([lo for lo, _ in BUCKETS[1:]])
    return np.searchsorted(edges, gap, side="right")


def chunk_gap(a: NDArray[np.int64], b: NDArray[np.int64], chunk: int) -> NDArray[np.int64]:
    return -(-np.abs(b - a) // chunk)


def load_trajectories(spec: str, demo_dirs: Sequence[Path], suites: Sequence[str], per_task: int | None) -> list:
    """Every demo of ``<dir>/<suite>.hdf5`` encoded by the suite's policy (its ``obs/*`` datasets are
    the observation keys it was recorded with)."""
    out: list[Trajectory] = []
    for s in suites:
        suite = get_suite(s).name
        files = [Path(d) / f"{suite}.hdf5" for d in demo_dirs if (Path(d) / f"{suite}.hdf5").exists()]
        if not files:
            raise FileNotFoundError(
                f"no {suite}.hdf5 in {', '.join(map(str, demo_dirs))}: collect scripted demos first "
                f"(b2ff collect-demos --suites {suite} --placements sampled --out {demo_dirs[0]})"
            )
        policy = make_policy(spec, suite)
        for path in files:
            with h5py.File(path, "r") as f:
                keys = sorted(f["data"])
                seen: dict[int, int] = {}
                for k in tqdm(keys, desc=f"encode {suite} demos", unit="demo", leave=False):
                    g = f["data"][k]
                    task = int(g.attrs["task_id"])
                    if per_task is not None and seen.get(task, 0) >= per_task:
                        continue
                    seen[task] = seen.get(task, 0) + 1
                    reset_policy(policy, str(g.attrs["instruction"]), seed=0, task=None)
                    obs = {n: g["obs"][n][()] for n in g["obs"]}
                    feats = np.stack(
                        [policy.encode({n: v[t] for n, v in obs.items()}) for t in range(len(g["actions"]))]
                    )
                    out.append(Trajectory(suite, f"{suite}/{path.parent.name}/{k}", feats.astype(np.float32)))
    return out


def split_trajectories(trajs: Sequence[Trajectory], seed: int = 0) -> tuple[list, list, list]:
    """80/10/10 (train, validation, test) by trajectory, by a hash of (seed, key)."""
    parts: tuple[list, list, list] = ([], [], [])
    for t in trajs:
        u = int.from_bytes(hashlib.sha256(f"{seed}/{t.key}".encode()).digest()[:8], "little") / 2**64
        parts[0 if u < 0.8 else 1 if u < 0.9 else 2].append(t)
    return parts


def sample(trajs: Sequence[Trajectory], n: int, cfg: ProxyConfig, rng: np.random.Generator) -> dict[str, Any]:
    """``n`` anchors (trajectory, a) with a gap pair (b, bucket; buckets stratified: each anchor draws a
    bucket uniformly among those its trajectory reaches) and, where the trajectory allows, a triplet
    (positive p within one chunk, negative > ``negative_chunks`` chunks away)."""
    lens = np.array([len(t.feats) for t in trajs])
    ti = rng.choice(len(trajs), size=n, p=lens / lens.sum())
    a = (rng.random(n) * lens[ti]).astype(np.int64)
    b, bucket = np.zeros(n, np.int64), np.zeros(n, np.int64)
    p, neg, has_neg = np.zeros(n, np.int64), np.zeros(n, np.int64), np.zeros(n, bool)
    L, far = cfg.chunk, cfg.negative_chunks * cfg.chunk
    for i in range(n):
        T, ai = int(lens[ti[i]]), int(a[i])
        others = np.delete(np.arange(T), ai)
        bk = gap_bucket(chunk_gap(np.full(len(others), ai), others, L))
        have = np.unique(bk)
        choice = rng.choice(have)
        b[i] = rng.choice(others[bk == choice])
        bucket[i] = choice
        near = others[np.abs(others - ai) <= L]
        p[i] = rng.choice(near) if len(near) else ai
        fars = others[np.abs(others - ai) > far]
        if len(fars) and len(near):
            neg[i], has_neg[i] = rng.choice(fars), True
    return {"traj": ti, "a": a, "b": b, "bucket": bucket, "p": p, "n": neg, "has_neg": has_neg}


def _tensors(trajs: Sequence[Trajectory], s: dict[str, Any], key: str) -> Any:
    import torch

    return torch.from_numpy(np.stack([trajs[t].feats[j] for t, j in zip(s["traj"], s[key], strict=True)]))


def proxy_losses(
    model: Any, head: Any, suite: str, za: Any, zb: Any, zp: Any, zn: Any, bucket: Any, has_neg: Any, cfg: ProxyConfig
) -> dict[str, Any]:  # noqa: E501
    """L_TCN (cosine distance, margin), L_gap (cross-entropy) and their sum; ranking and gap accuracy."""
    import torch
    import torch.nn.functional as F

    sa, sb = model.step(suite, za), model.step(suite, zb)
    logits = head(model.pair_tokens(sa, sb[:, None])[:, 0])
    l_gap = F.cross_entropy(logits, bucket)
    dist = lambda u, v: 1 - F.cosine_similarity(u, v, dim=-1)  # noqa: E731
    if bool(has_neg.any()):
        sp, sn = model.step(suite, zp[has_neg]), model.step(suite, zn[has_neg])
        d_ap, d_an = dist(sa[has_neg], sp), dist(sa[has_neg], sn)
        l_tcn = torch.clamp(d_ap - d_an + cfg.margin, min=0).mean()
        rank = (d_ap < d_an).float().mean()
    else:
        l_tcn = rank = sa.sum() * 0.0
    acc = (logits.argmax(1) == bucket).float().mean()
    return {"loss": l_tcn + cfg.beta_gap * l_gap, "tcn": l_tcn, "gap": l_gap, "rank_acc": rank, "gap_acc": acc}


def train_proxy(model: Any, trajs: Sequence[Trajectory], cfg: ProxyConfig, seed: int) -> dict[str, Any]:
    """Stage 1 on ``model``'s step and pair projectors, in place; returns the metrics (test part too)."""
    import torch

    train, val, test = split_trajectories(trajs)
    head = torch.nn.Linear(model.cfg.width, len(BUCKETS))  # the gap head, discarded afterwards
    params = [*model.step_in.parameters(), *model.step_out.parameters(), *model.pair.parameters(), *head.parameters()]
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    steps = max(1, cfg.anchors_per_epoch // cfg.batch) * cfg.epochs
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=steps)
    rng = np.random.default_rng(seed)
    suites = sorted({t.suite for t in train})
    by = {s: [t for t in train if t.suite == s] for s in suites}
    hist = []
    for _ in tqdm(range(cfg.epochs), desc=f"seed {seed} proxy init", unit="epoch", leave=False):
        model.train()
        for _ in range(max(1, cfg.anchors_per_epoch // cfg.batch)):
            s = suites[int(rng.integers(len(suites)))]
            smp = sample(by[s], cfg.batch, cfg, rng)
            t = {k: _tensors(by[s], smp, k) for k in ("a", "b", "p", "n")}
            out = proxy_losses(
                model, head, s, t["a"], t["b"], t["p"], t["n"], torch.from_numpy(smp["bucket"]),
                torch.from_numpy(smp["has_neg"]), cfg,
            )  # fmt: skip
            opt.zero_grad(set_to_none=True)
            out["loss"].backward()
            opt.step()
            sched.step()
        hist.append(evaluate_proxy(model, head, val, cfg))
    return {
        "epochs": hist,
        "test": evaluate_proxy(model, head, test, cfg),
        "trajectories": [len(train), len(val), len(test)],
    }


def evaluate_proxy(model: Any, head: Any, trajs: Sequence[Trajectory], cfg: ProxyConfig, n: int = 2048) -> dict:
    """Gap accuracy and TCN ranking accuracy on ``trajs`` (a fixed sample: seed 0)."""
    import torch

    if not trajs:
        return {}
    model.eval()
    gap_hits = rank_hits = anchors = triplets = 0.0
    with torch.no_grad():
        for s in sorted({t.suite for t in trajs}):
            ts = [t for t in trajs if t.suite == s]
            smp = sample(ts, n, cfg, np.random.default_rng(0))
            t = {k: _tensors(ts, smp, k) for k in ("a", "b", "p", "n")}
            out = proxy_losses(
                model, head, s, t["a"], t["b"], t["p"], t["n"], torch.from_numpy(smp["bucket"]),
                torch.from_numpy(smp["has_neg"]), cfg,
            )  # fmt: skip
            k = int(smp["has_neg"].sum())  # anchors with a triplet (a trajectory long enough for a negative)
            gap_hits += float(out["gap_acc"]) * n
            rank_hits += float(out["rank_acc"]) * k
            anchors, triplets = anchors + n, triplets + k
    return {
        "gap_acc": gap_hits / anchors,
        "rank_acc": rank_hits / triplets if triplets else float("nan"),
        "triplets": int(triplets),
        "anchors": int(anchors),
    }
