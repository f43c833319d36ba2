"""Demonstrations -> training arrays for the reference policy.

Reads ``b2ff collect-demos`` suite files (``<demos>/<suite>.hdf5``) and turns every demo into
features ``x`` (T, F), action labels (T, 7) and its task id. Samples are drawn per time step t:

    foresight   x_t -> x_{t+L}                        (clamped at the demo's end)
    action      (x_t, x_{t+kL}) -> a_{t:t+L}          k in 1..K: hindsight goals several chunks ahead

Past the end, actions are padded with the last gripper command and a zero arm motion (hold still).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from numpy.typing import NDArray

from b2ff_policy.reference.features import FeatureSpec


@dataclasses.dataclass
class DemoArrays:
    """All demos of one suite, concatenated: per-step rows plus per-demo offsets."""

    x: NDArray[np.float32]  # (N, F) features
    actions: NDArray[np.float32]  # (N, 7) labels (the expert's clean action)
    task: NDArray[np.int64]  # (N,) task id
    start: NDArray[np.int64]  # (N,) row of the step's demo start
    end: NDArray[np.int64]  # (N,) one past the demo's last row
    instructions: dict[int, str]
    n_demos: int
    placements: str = "init-states"  # how the demos' start states were drawn (collect-demos --placements)
    cdf: NDArray[np.float64] | None = None  # (N,) cumulative row probabilities (None: rows uniform)
    nominal: NDArray[np.bool_] | None = None  # (N,) rows of clean demos (no DART noise, not a takeover)
    # (N,) rows that may serve as an action-head goal (train-policy --familiar-goals, ``familiar_rows``);
    # None: every row. A sample whose goal row is not familiar gets weight 0 in the action loss.
    familiar: NDArray[np.bool_] | None = None

    def sample(
        self,
        rng: np.random.Generator,
        batch: int,
        chunk: int,
        max_k: int,
        shift_xy: float = 0.0,
        xy_masks: NDArray[np.float32] | None = None,
    ) -> dict[str, NDArray[Any]]:
        """A batch of (x_t, x_{t+L}, goal x_{t+kL}, a_{t:t+L}, task).

        ``shift_xy`` > 0: translation augmentation. Each sample's scene (eef and objects, in x_t, x_{t+L}
        and the goal alike) moves by one uniform table-plane offset in [-shift_xy, shift_xy]^2;
        ``xy_masks`` (n_tasks, 2, F) from ``features.world_xy_masks`` says which features move. Delta-eef
        actions and object-eef offsets are unchanged by it, so the policy cannot lean on where things
        are in the world, only on where they are relative to the gripper."""
        if self.cdf is None:
            i = rng.integers(0, len(self.x), batch)
        else:
            i = np.minimum(np.searchsorted(self.cdf, rng.random(batch), side="right"), len(self.x) - 1)
        last = self.end[i] - 1
        nxt = np.minimum(i + chunk, last)
        k = rng.integers(1, max_k + 1, batch)
        goal = np.minimum(i + k * chunk, last)
        steps = i[:, None] + np.arange(chunk)[None, :]  # (B, L)
        inside = steps <= last[:, None]
        a = self.actions[np.minimum(steps, last[:, None])]
        pad = np.zeros_like(a)
        pad[..., 6] = self.actions[last, 6][:, None]  # hold the gripper, do not move the arm
        a = np.where(inside[..., None], a, pad)
        x, x_next, x_goal = self.x[i], self.x[nxt], self.x[goal]
        weight = None if self.familiar is None else self.familiar[goal].astype(np.float32)
        if shift_xy > 0:
            if xy_masks is None:
                raise ValueError("shift_xy needs xy_masks")
            d = rng.uniform(-shift_xy, shift_xy, (batch, 2)).astype(np.float32)
            m = xy_masks[self.task[i]]  # (B, 2, F)
            shift = d[:, 0:1] * m[:, 0] + d[:, 1:2] * m[:, 1]
            x, x_next, x_goal = x + shift, x_next + shift, x_goal + shift
        out = {"x": x, "next": x_next, "goal": x_goal, "actions": a, "task": self.task[i]}
        if weight is not None:
            out["weight"] = weight
        return out


def load_suite_demos(path: Path, spec: FeatureSpec, task_counts: dict[int, tuple[int, int]]) -> DemoArrays:
    """Features and labels of every demo in ``path``; ``task_counts[task] = (n_objects, n_joints)``."""
    if not path.exists():
        raise FileNotFoundError(
            f"{path} not found: run `b2ff collect-demos` (takeover demos: `b2ff collect-takeovers`) first; "
            "the README says how"
        )
    xs, acts, tasks, starts, ends, clean = [], [], [], [], [], []
    instructions: dict[int, str] = {}
    row = 0
    with h5py.File(path, "r") as f:
        placements = str(f["data"].attrs.get("placements", "init-states"))
        keys = sorted(f["data"].keys())
        for key in keys:
            g = f["data"][key]
            t = int(g.attrs["task_id"])
            instructions[t] = str(g.attrs["instruction"])
            n_obj, n_j = task_counts[t]
            x = spec(g["obs/state"][()], g["obs/object_state"][()], n_obj, n_j)
            n = len(x)
            xs.append(x)
            acts.append(np.asarray(g["actions"][()], np.float32))
            tasks.append(np.full(n, t, np.int64))
            starts.append(np.full(n, row, np.int64))
            ends.append(np.full(n, row + n, np.int64))
            clean.append(np.full(n, float(g.attrs.get("noise_std", 0.0)) == 0.0))
            row += n
    if not xs:
        raise ValueError(f"{path} holds no demos")
    return DemoArrays(
        x=np.concatenate(xs),
        actions=np.concatenate(acts),
        task=np.concatenate(tasks),
        start=np.concatenate(starts),
        end=np.concatenate(ends),
        instructions=instructions,
        n_demos=len(keys),
        placements=placements,
        nominal=np.concatenate(clean),
    )


def concat_demos(parts: list[DemoArrays], shares: list[float] | None = None) -> DemoArrays:
    """Several suite files' demos as one set (rows re-offset); ``placements`` joins the parts' modes.

    ``shares`` (one per part, summing to 1): the expected share of each batch drawn from each part
    (rows uniform within a part); None: rows uniform over all parts."""
    if shares is not None:
        if len(shares) != len(parts) or min(shares) < 0 or abs(sum(shares) - 1.0) > 1e-9:
            raise ValueError(f"shares {shares} must be {len(parts)} non-negative numbers summing to 1")
    if len(parts) == 1:
        return parts[0]
    offsets = np.cumsum([0] + [len(p.x) for p in parts[:-1]])
    instructions: dict[int, str] = {}
    for p in parts:
        for t, s in p.instructions.items():
            if instructions.setdefault(t, s) != s:
                raise ValueError(f"task {t} has two instructions in the demo files: {instructions[t]!r} vs {s!r}")
    return DemoArrays(
        x=np.concatenate([p.x for p in parts]),
        actions=np.concatenate([p.actions for p in parts]),
        task=np.concatenate([p.task for p in parts]),
        start=np.concatenate([p.start + o for p, o in zip(parts, offsets, strict=True)]),
        end=np.concatenate([p.end + o for p, o in zip(parts, offsets, strict=True)]),
        instructions=instructions,
        n_demos=sum(p.n_demos for p in parts),
        placements="+".join(dict.fromkeys(p.placements for p in parts)),
        nominal=None if any(p.nominal is None for p in parts) else np.concatenate([p.nominal for p in parts]),
        cdf=None
        if shares is None
        else np.cumsum(np.concatenate([np.full(len(p.x), w / len(p.x)) for p, w in zip(parts, shares, strict=True)])),
    )


def familiar_rows(
    data: DemoArrays, sd: NDArray[np.floating], chunk: int, quantile: float = 0.9, block: int = 4096
) -> tuple[NDArray[np.bool_], float]:
    """Issue 39, lever 4 ("goals filtered to familiar states", B2FF-aware training): which rows are familiar,
    i.e. within tau of the nearest nominal row of the same task in standardised features (``x / sd``), tau
    the ``quantile`` of the nominal rows' one-chunk displacements |x_{t+L} - x_t| / sd (fixed in advance).
    Nominal rows are familiar by definition. Returns (familiar (N,), tau)."""
    import torch

    if data.nominal is None or not data.nominal.any():
        raise ValueError("familiar goals need nominal rows (clean demos: noise_std 0)")
    z = torch.from_numpy(np.asarray(data.x / sd, np.float32))
    idx = np.arange(len(data.x))
    nxt = np.minimum(idx + chunk, data.end - 1)
    nom = np.flatnonzero(data.nominal)
    tau = float(np.quantile(torch.linalg.norm(z[nxt[nom]] - z[nom], dim=1).numpy(), quantile))
    out = data.nominal.copy()
    for t in np.unique(data.task):
        ref = z[torch.from_numpy(np.flatnonzero(data.nominal & (data.task == t)))]
        rows = np.flatnonzero(~data.nominal & (data.task == t))
        for k in range(0, len(rows), block):
            r = rows[k : k + block]
            if len(ref):
                out[r] = torch.cdist(z[torch.from_numpy(r)], ref).min(dim=1).values.numpy() <= tau
    return out, tau
