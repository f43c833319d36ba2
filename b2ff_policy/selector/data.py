"""Recovery groups for the selector (paper App. D.3), from ``b2ff collect-labels`` files.

A group is one recovery context: o_f, H_f (up to 4 observations, oldest first), C_f (up to 5
candidates) as the frozen policy's ``encode`` features, each candidate's success label and offset, and
the instance's id, failure type and bin. Batches are (B, ...) tensors of one suite (feature dims differ
between suites), padded with validity masks.
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

MAX_HISTORY = 4  # |H_f| (paper Sec. 4.1)
MAX_CANDIDATES = 5  # |Delta|


@dataclasses.dataclass(frozen=True)
class Group:
    """One recovery context and its counterfactual labels."""

    suite: str
    instance: str
    type: str
    bin: int
    obs: NDArray[np.float32]  # (D,) encode(o_f)
    history: NDArray[np.float32]  # (H, D) encode of H_f, oldest first (o_f last)
    candidates: NDArray[np.float32]  # (C, D) encode of C_f
    labels: NDArray[np.bool_]  # (C,) success when the candidate is held for W chunks
    offsets: NDArray[np.int64]  # (C,) delta of each candidate
    no_fix_success: bool | None  # the same context without a fix
    policy_sha: str
    # over noise draws (``--draws K``; K = 1 for a file of one draw): each candidate's success rate and
    # no-fix's (None when no-fix did not run); ``labels`` stays draw 0's
    rates: NDArray[np.float64] | None = None  # (C,)
    no_fix_rate: float | None = None
    draws: int = 1  # K

    def __post_init__(self) -> None:
        if self.rates is None:
            object.__setattr__(self, "rates", self.labels.astype(np.float64))
        if self.no_fix_rate is None and self.no_fix_success is not None and self.draws == 1:
            object.__setattr__(self, "no_fix_rate", float(self.no_fix_success))

    @property
    def kind(self) -> str:
        if not self.labels.any():
            return "all-fail"
        return "all-success" if self.labels.all() else "mixed"


def load_groups(paths: Sequence[str | Path]) -> list[Group]:
    """Every group of the given ``oracle_<suite>_<split>.hdf5`` files (contexts with candidates only)."""
    from b2ff_policy.oracle_data import load_oracle_dataset

    out: list[Group] = []
    for p in paths:
        for s in load_oracle_dataset(p):
            if len(s["labels"]) == 0:
                continue
            a = s["attrs"]
            nf = a.get("no_fix_success", "")
            dl = np.asarray(s["draw_labels"], bool)
            nfd = s.get("no_fix_draws")
            out.append(
                Group(
                    suite=str(a["suite"]),
                    instance=str(a["instance"]),
                    type=str(a["type"]),
                    bin=int(a["bin"]),
                    obs=np.asarray(s["obs_encoding"], np.float32),
                    history=np.asarray(s["history_encodings"], np.float32)[-MAX_HISTORY:],
                    candidates=np.asarray(s["candidate_encodings"], np.float32),
                    labels=np.asarray(s["labels"], bool),
                    offsets=np.asarray(s["candidate_offsets"], np.int64),
                    no_fix_success=None if isinstance(nf, str) else bool(nf),
                    policy_sha=str(a.get("policy_sha", "")),
                    rates=dl.mean(axis=0),
                    no_fix_rate=None if nfd is None else float(np.mean(nfd)),
                    draws=len(dl),
                )
            )
    return out


def split_by_instance(groups: Sequence[Group], val_fraction: float, seed: int) -> tuple[list[Group], list[Group]]:
    """(train, validation): each instance wholly on one side, chosen by a hash of (seed, instance), so
    the split does not depend on the order or number of files."""

    def u(g: Group) -> float:
        h = hashlib.sha256(f"{seed}/{g.suite}/{g.instance}".encode()).digest()
        return int.from_bytes(h[:8], "little") / 2**64

    train = [g for g in groups if u(g) >= val_fraction]
    val = [g for g in groups if u(g) < val_fraction]
    return train, val


def collate(groups: Sequence[Group], offsets: Sequence[int] = (-1, 0, 1, 2, 4)) -> dict[str, Any]:
    """One suite's groups as padded tensors: obs (B, D), history (B, 4, D) + history_valid, candidates
    (B, 5, D) + candidate_valid, labels (B, 5), offset_index (B, 5) into ``offsets`` (-1: padded)."""
    import torch

    suites = {g.suite for g in groups}
    if len(suites) != 1:
        raise ValueError(f"a batch holds one suite's groups, got {sorted(suites)}")
    d = groups[0].obs.shape[0]
    b = len(groups)
    hist = np.zeros((b, MAX_HISTORY, d), np.float32)
    hv = np.zeros((b, MAX_HISTORY), bool)
    cand = np.zeros((b, MAX_CANDIDATES, d), np.float32)
    cv = np.zeros((b, MAX_CANDIDATES), bool)
    lab = np.zeros((b, MAX_CANDIDATES), np.float32)
    off = np.full((b, MAX_CANDIDATES), -1, np.int64)
    delta = np.zeros((b, MAX_CANDIDATES), np.int64)
    pos = {o: i for i, o in enumerate(offsets)}
    for i, g in enumerate(groups):
        h, c = len(g.history), len(g.candidates)
        hist[i, MAX_HISTORY - h :], hv[i, MAX_HISTORY - h :] = g.history, True  # right-aligned: o_f last
        cand[i, :c], cv[i, :c], lab[i, :c] = g.candidates[:MAX_CANDIDATES], True, g.labels[:MAX_CANDIDATES]
        off[i, :c] = [pos.get(int(o), -1) for o in g.offsets[:MAX_CANDIDATES]]
        delta[i, :c] = g.offsets[:MAX_CANDIDATES]
    t = torch.from_numpy
    return {
        "suite": groups[0].suite,
        "obs": t(np.stack([g.obs for g in groups])),
        "history": t(hist),
        "history_valid": t(hv),
        "candidates": t(cand),
        "candidate_valid": t(cv),
        "labels": t(lab),
        "offset_index": t(off),
        "offsets": t(delta),
    }


def batches(groups: Sequence[Group], size: int, rng: np.random.Generator | None) -> Iterator[list[Group]]:
    """Suite-homogeneous batches of at most ``size`` groups; shuffled when ``rng`` is given (the batch
    order mixes suites), in a fixed order otherwise."""
    by_suite: dict[str, list[Group]] = {}
    for g in groups:
        by_suite.setdefault(g.suite, []).append(g)
    chunks: list[list[Group]] = []
    for s in sorted(by_suite):
        gs = list(by_suite[s])
        if rng is not None:
            gs = [gs[i] for i in rng.permutation(len(gs))]
        chunks += [gs[k : k + size] for k in range(0, len(gs), size)]
    if rng is not None:
        chunks = [chunks[i] for i in rng.permutation(len(chunks))]
    yield from chunks
