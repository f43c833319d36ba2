"""How stable are the counterfactual labels (paper App. D.3)? The same recovery contexts labelled again
with the policy's actions nudged by tiny noise: if a candidate's success flips under a perturbation far
below anything a selector can see, part of the oracle's headroom is luck that no selector can capture.

    PYTHONPATH=benchmarks b2ff collect-labels --split train --n 10 --out runs/labels/train_perturbed \
        --policy "label_stability:make_perturbed,sigma=0.001"
    python benchmarks/label_stability.py --labels runs/labels/train --against runs/labels/train_perturbed --publish

``make_perturbed`` wraps a policy spec (default ``reference``) and adds N(0, sigma^2) to every action
of every chunk it returns, clipped to [-1, 1]. The noise is a pure function of the observation (seeded
by a hash of its arrays), so the wrapped policy stays deterministic and shared-prefix branching still
holds; the bank, built from the clean first observation by ``imagine``, is unchanged, so C_f is the same.
Compared per (instance, candidate offset): how often the label flips, per suite and group kind; how
often the ``no-fix`` outcome flips; and the oracle (any candidate succeeds) on both sides.
"""

from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path
from typing import Any

import numpy as np
import tyro
from _publish import show  # benchmarks/_publish.py


class PerturbedPolicy:
    """A policy whose action chunks carry tiny observation-seeded noise; everything else delegated."""

    deterministic = True

    def __init__(self, inner: Any, sigma: float) -> None:
        self.inner, self.sigma = inner, float(sigma)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    @property
    def obs_mode(self) -> str:
        return getattr(self.inner, "obs_mode", "state")

    def fingerprint(self) -> dict[str, Any]:
        from b2ff_policy.policies import fingerprint

        return {"inner": fingerprint(self.inner)["sha"], "sigma": self.sigma, "perturbed": "label_stability"}

    def _noisy(self, obs: Any, chunk: np.ndarray) -> np.ndarray:
        h = hashlib.sha256()
        for k in sorted(obs):
            h.update(np.ascontiguousarray(obs[k]).tobytes())
        rng = np.random.default_rng(int.from_bytes(h.digest()[:8], "little"))
        out = np.asarray(chunk, np.float32) + rng.normal(0.0, self.sigma, np.shape(chunk)).astype(np.float32)
        return np.clip(out, -1.0, 1.0).astype(np.float32)

    def predict(self, obs: Any) -> tuple[Any, np.ndarray]:
        m, chunk = self.inner.predict(obs)
        return m, self._noisy(obs, chunk)

    def act(self, obs: Any, milestone: Any) -> np.ndarray:
        return self._noisy(obs, self.inner.act(obs, milestone))


def make_perturbed(suite: str, sigma: float = 1e-3, inner: str = "reference") -> PerturbedPolicy:
    from b2ff_policy.policies import make_policy

    return PerturbedPolicy(make_policy(inner, suite), sigma)


@dataclasses.dataclass(frozen=True)
class Args:
    labels: Path = Path("runs/labels/train")  # the original collect-labels dir
    against: Path = Path("runs/labels/train_perturbed")  # the same contexts with the perturbed policy
    split: str = "train"
    publish: bool = False  # append to benchmarks/results/label_stability.md


def main(args: Args) -> None:
    from b2ff_policy.selector.data import load_groups

    def groups(d: Path) -> dict[tuple[str, str], Any]:
        return {(g.suite, g.instance): g for g in load_groups(sorted(d.glob(f"oracle_*_{args.split}.hdf5")))}

    a, b = groups(args.labels), groups(args.against)
    both = sorted(set(a) & set(b))
    if not both:
        raise SystemExit(f"no recovery context in both {args.labels} and {args.against}")
    rows = []
    for k in both:
        ga, gb = a[k], b[k]
        pos = {int(o): i for i, o in enumerate(gb.offsets)}
        pairs = [(bool(ga.labels[i]), bool(gb.labels[pos[int(o)]])) for i, o in enumerate(ga.offsets) if int(o) in pos]
        rows.append(
            {
                "suite": k[0],
                "kind": ga.kind,
                "pairs": pairs,
                "no_fix": (ga.no_fix_success, gb.no_fix_success),
                "oracle": (bool(ga.labels.any()), bool(gb.labels.any())),
            }
        )
    lines = [
        f"`{args.labels}` against `{args.against}`: {len(both)} recovery contexts in both "
        f"({len(set(a) - set(b))} only in the first, {len(set(b) - set(a))} only in the second).",
        "",
        "| suite | contexts | candidate labels | flipped | flipped in mixed groups | no-fix flipped "
        "| oracle (first / second) |",
        "|---|---|---|---|---|---|---|",
    ]
    for s in [*sorted({r["suite"] for r in rows}), "all"]:
        rs = [r for r in rows if s in ("all", r["suite"])]
        p = [x for r in rs for x in r["pairs"]]
        pm = [x for r in rs if r["kind"] == "mixed" for x in r["pairs"]]
        nf = [r["no_fix"] for r in rs if None not in r["no_fix"]]
        flip = sum(x != y for x, y in p)
        flip_m = sum(x != y for x, y in pm)
        nflip = sum(x != y for x, y in nf)
        o1, o2 = (100 * np.mean([r["oracle"][i] for r in rs]) for i in (0, 1))
        lines.append(
            f"| {s} | {len(rs)} | {len(p)} | {flip} ({100 * flip / max(1, len(p)):.1f}%) | "
            f"{flip_m} of {len(pm)} ({100 * flip_m / max(1, len(pm)):.1f}%) | {nflip} of {len(nf)} | "
            f"{o1:.1f} / {o2:.1f} |"
        )
    text = "\n".join(lines)
    show("label_stability", text, args.publish)


if __name__ == "__main__":
    main(tyro.cli(Args))
