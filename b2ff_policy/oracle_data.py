"""The candidate oracle's dataset: counterfactual per-candidate success labels with their recovery
context (o_f, H_f, C_f and encodings), the learned selector's supervision (paper App. D).

One HDF5 file per (suite, split), one group per (instance, seed): arrays from
``harness.oracle_context`` plus attrs (instance id, suite, task, failure type/bin, seed, policy
checkpoint). Written by ``b2ff leaderboard`` when the oracle runs; reusable without rerunning.

Over noise draws (``--draws K``, ``b2ff_policy.draws``), format 2: ``labels`` (C,) stays draw 0's,
``draw_labels`` (K, C) and ``no_fix_draws`` (K,) hold every draw's outcomes, ``draws`` (K,) which draws
they are. With ``--draw-from start`` every draw is a context of its own: one group per (instance, draw)
(``<instance>__seed<s>__draw<j>``; attrs ``source_instance``, ``draw``), K = 1 in each. Files of format
1 load as K = 1.

    from b2ff_policy.oracle_data import load_oracle_dataset
    samples = load_oracle_dataset("runs/leaderboard/oracle_Object_test.hdf5")
    samples[0]["labels"], samples[0]["candidate_encodings"], samples[0]["attrs"]["type"]
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import h5py
import numpy as np

FORMAT = "b2ff-oracle-dataset/2"
FORMATS = ("b2ff-oracle-dataset/1", FORMAT)  # what load_oracle_dataset reads


def group_name(instance: str, seed: int, draw: int | None = None) -> str:
    """A sample's group: one per (instance, seed), or per (instance, seed, draw) for contexts moved by
    noise from the start (``draw`` given, > 0; draw 0 is the instance's own context)."""
    return f"{instance}__seed{seed}" + (f"__draw{draw}" if draw else "")


def context_id(instance: str, draw: int) -> str:
    """The id of the context that draw ``draw`` of ``instance`` made (``--draw-from start``)."""
    return instance if draw == 0 else f"{instance}@draw{draw}"


def write_sample(
    path: str | Path,
    instance: str,
    seed: int,
    arrays: dict[str, np.ndarray],
    attrs: dict[str, Any],
    *,
    draw: int | None = None,
) -> None:
    """Add (or replace) one sample (gzip-compressed arrays). Single writer: the leaderboard's main process."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "a") as f:
        if f.attrs.get("format", FORMAT) not in FORMATS:
            raise ValueError(f"{path} is {f.attrs['format']!r}, not one of {', '.join(FORMATS)}")
        if f.attrs.get("format", FORMAT) != FORMAT and len(f):
            raise ValueError(f"{path} holds samples of {f.attrs['format']!r}: write {FORMAT} to another file")
        f.attrs["format"] = FORMAT
        name = group_name(instance, seed, draw)
        if name in f:
            del f[name]
        g = f.create_group(name)
        for k, v in arrays.items():
            v = np.asarray(v)
            big = v.ndim > 0 and v.size >= 64
            g.create_dataset(k, data=v, **({"compression": "gzip", "compression_opts": 4} if big else {}))
        for k, v in attrs.items():
            g.attrs[k] = "" if v is None else v
        f.flush()


def has_sample(path: str | Path, instance: str, seed: int, *, draw: int | None = None, draws: int = 1) -> bool:
    """Whether the sample exists and holds at least ``draws`` draws (a K = 1 sample lacks draws 1..)."""
    path = Path(path)
    if not path.exists():
        return False
    with h5py.File(path, "r") as f:
        name = group_name(instance, seed, draw)
        if name not in f:
            return False
        g = f[name]
        have = g["draw_labels"].shape[0] if "draw_labels" in g else 1
        return have >= draws


def load_oracle_dataset(path: str | Path) -> list[dict[str, Any]]:
    """Every sample: its arrays by name (``obs/state``, ``history/state``, ``labels``, ...) and ``attrs``."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path} not found: run `b2ff leaderboard` with the oracle rule to create it")
    out = []
    with h5py.File(path, "r") as f:
        fmt = f.attrs.get("format", FORMATS[0])
        if fmt not in FORMATS:
            raise ValueError(f"{path} is {fmt!r}, not one of {', '.join(FORMATS)}: made by another b2ff version")
        for name in sorted(f):
            g = f[name]
            sample: dict[str, Any] = {"attrs": dict(g.attrs)}

            def visit(key: str, obj: Any, sample: dict[str, Any] = sample) -> None:
                if isinstance(obj, h5py.Dataset):
                    sample[key] = obj[()]

            g.visititems(visit)
            out.append(_with_draws(sample))
    return out


def _with_draws(sample: dict[str, Any]) -> dict[str, Any]:
    """A format-1 sample (or one without no-fix rows) as K = 1: ``draw_labels`` (1, C), ``draws`` [0],
    ``no_fix_draws`` (1,) from ``no_fix_success`` where known."""
    lab = np.asarray(sample["labels"], bool)
    sample.setdefault("draw_labels", lab[None, :])
    sample.setdefault("draws", np.zeros(1, np.int64))
    if "no_fix_draws" not in sample:
        nf = sample["attrs"].get("no_fix_success", "")
        if not isinstance(nf, str) and len(sample["draw_labels"]) == 1:
            sample["no_fix_draws"] = np.asarray([bool(nf)])
    return sample


def label_mix(samples: list[dict[str, Any]]) -> dict[str, int]:
    """How many samples have all candidates failing, all succeeding, or a mix (the selector learns
    only from the mixed ones)."""
    mix = {"all-fail": 0, "all-success": 0, "mixed": 0, "no-candidates": 0}
    for s in samples:
        lab = np.asarray(s["labels"], bool)
        if lab.size == 0:
            mix["no-candidates"] += 1
        elif lab.all():
            mix["all-success"] += 1
        elif not lab.any():
            mix["all-fail"] += 1
        else:
            mix["mixed"] += 1
    return mix
