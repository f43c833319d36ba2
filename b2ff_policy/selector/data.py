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

from b2ff_policy.oracle_data import load_oracle_dataset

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
    # where the context comes from (folds are grouped by (suite, task, init state): App. D.3 contexts of one
    # init state never straddle folds) and f, the recovery entry index; -1 / "" when unknown
    task_id: int = -1
    init_state: int = -1
    f: int = 0
    source: str = ""  # the instance a --draw-from start context was drawn from (else the instance)
    outcomes: NDArray[np.float64] | None = None  # (K, C + 1) per draw: each candidate's success, then no-fix's
    policy: str = ""  # the policy spec the labels were collected with (collect-labels --policy)

    def with_draws(self, k: int) -> Group:
        """The group as if only its first ``k`` draws had run (rates over those; the scaling study)."""
        if self.outcomes is None or k >= self.draws:
            return self
        o = self.outcomes[:k]
        nf = None if np.isnan(o[:, -1]).any() else float(o[:, -1].mean())
        return dataclasses.replace(self, rates=o[:, :-1].mean(0), no_fix_rate=nf, draws=k, outcomes=o)

    def __post_init__(self) -> None:
        if self.rates is None:
            object.__setattr__(self, "rates", self.labels.astype(np.float64))
        if self.no_fix_rate is None and self.no_fix_success is not None and self.draws == 1:
            object.__setattr__(self, "no_fix_rate", float(self.no_fix_success))

    @property
    def kind(self) -> str:
        """all-fail / all-success / mixed, on the success rates over draws (issue 26: not on one draw)."""
        r = np.asarray(self.rates)
        if not (r > 0).any():
            return "all-fail"
        return "all-success" if (r >= 1).all() else "mixed"

    @property
    def key(self) -> tuple[str, int, int]:
        """(suite, task, init state): the unit of cross-validation folds and held-out parts."""
        if self.task_id < 0 or self.init_state < 0:  # an old file without them: the instance stands alone
            return (
                self.suite,
                -1,
                int.from_bytes(hashlib.sha256((self.source or self.instance).encode()).digest()[:4], "little"),
            )
        return (self.suite, self.task_id, self.init_state)

    def option_rates(self) -> NDArray[np.float64]:
        """(C + 1,) expected success of each option: C_f's candidates, then no-fix (NaN when unknown)."""
        nf = np.nan if self.no_fix_rate is None else float(self.no_fix_rate)
        return np.append(np.asarray(self.rates, np.float64), nf)


def load_groups(paths: Sequence[str | Path]) -> list[Group]:
    """Every group of the given ``oracle_<suite>_<split>.hdf5`` files (contexts with candidates only)."""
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
                    task_id=int(a.get("task_id", -1)),
                    init_state=int(a.get("init_state_id", -1)),
                    f=int(np.asarray(s.get("f", 0))),
                    source=str(a.get("source_instance", a["instance"])),
                    policy=str(a.get("policy", "")),
                    outcomes=np.concatenate(
                        [
                            dl.astype(np.float64),
                            (
                                np.full((len(dl), 1), np.nan)
                                if nfd is None
                                else np.asarray(nfd, np.float64).reshape(-1, 1)
                            ),
                        ],
                        axis=1,
                    ),
                )
            )
    return out


def key_fraction(key: tuple, seed: int) -> float:
    """A uniform number in [0, 1) from (seed, key): hash-based, so a split does not depend on the order
    or number of files."""
    h = hashlib.sha256(f"{seed}/{'/'.join(map(str, key))}".encode()).digest()
    return int.from_bytes(h[:8], "little") / 2**64


def split_by_init_state(groups: Sequence[Group], fraction: float, seed: int) -> tuple[list[Group], list[Group]]:
    """(rest, held out): every (suite, task, init state) wholly on one side, ``fraction`` of them held out."""
    rest = [g for g in groups if key_fraction(g.key, seed) >= fraction]
    held = [g for g in groups if key_fraction(g.key, seed) < fraction]
    return rest, held


def split_by_instance(groups: Sequence[Group], val_fraction: float, seed: int) -> tuple[list[Group], list[Group]]:
    """(train, validation): each instance wholly on one side, chosen by a hash of (seed, instance), so
    the split does not depend on the order or number of files."""

    def u(g: Group) -> float:
        h = hashlib.sha256(f"{seed}/{g.suite}/{g.instance}".encode()).digest()
        return int.from_bytes(h[:8], "little") / 2**64

    train = [g for g in groups if u(g) >= val_fraction]
    val = [g for g in groups if u(g) < val_fraction]
    return train, val


NO_FIX = 99  # the "offset" of the no-fix option (b2ff-abstain's extra slot, after C_f's five)


def collate(
    groups: Sequence[Group], offsets: Sequence[int] = (-1, 0, 1, 2, 4), *, soft: bool = False, abstain: bool = False
) -> dict[str, Any]:
    """One suite's groups as padded tensors: obs (B, D), history (B, 4, D) + history_valid, candidates
    (B, 5, D) + candidate_valid, labels (B, 5), offset_index (B, 5) into ``offsets`` (-1: padded).

    ``soft``: labels are the success rates over draws (issue 26) instead of draw 0's labels. ``abstain``:
    a sixth slot, no-fix (``b2ff-abstain``'s C_f + {no-fix}): zero features, offset ``NO_FIX``, offset index
    ``len(offsets)`` (the model's learned no-fix token), label the no-fix rate (0 when unknown)."""
    import torch

    suites = {g.suite for g in groups}
    if len(suites) != 1:
        raise ValueError(f"a batch holds one suite's groups, got {sorted(suites)}")
    d = groups[0].obs.shape[0]
    b = len(groups)
    slots = MAX_CANDIDATES + int(abstain)
    hist = np.zeros((b, MAX_HISTORY, d), np.float32)
    hv = np.zeros((b, MAX_HISTORY), bool)
    cand = np.zeros((b, slots, d), np.float32)
    cv = np.zeros((b, slots), bool)
    lab = np.zeros((b, slots), np.float32)
    off = np.full((b, slots), -1, np.int64)
    delta = np.zeros((b, slots), np.int64)
    pos = {o: i for i, o in enumerate(offsets)}
    for i, g in enumerate(groups):
        h, c = len(g.history), min(len(g.candidates), MAX_CANDIDATES)
        y = np.asarray(g.rates if soft else g.labels)
        hist[i, MAX_HISTORY - h :], hv[i, MAX_HISTORY - h :] = g.history, True  # right-aligned: o_f last
        cand[i, :c], cv[i, :c], lab[i, :c] = g.candidates[:c], True, y[:c]
        off[i, :c] = [pos.get(int(o), -1) for o in g.offsets[:c]]
        delta[i, :c] = g.offsets[:c]
        if abstain:
            nf = g.no_fix_rate if soft else g.no_fix_success
            cv[i, -1], off[i, -1], delta[i, -1], lab[i, -1] = True, len(offsets), NO_FIX, float(nf or 0.0)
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
        "abstain": abstain,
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
