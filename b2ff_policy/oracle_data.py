"""The candidate oracle's dataset: counterfactual per-candidate success labels with their recovery
context (o_f, H_f, C_f and encodings), the learned selector's supervision (paper App. D).

One HDF5 file per (suite, split), one group per (instance, seed): arrays from
``harness.oracle_context`` plus attrs (instance id, suite, task, failure type/bin, seed, policy
checkpoint). Written by ``b2ff leaderboard`` when the oracle runs; reusable without rerunning:

    from b2ff_policy.oracle_data import load_oracle_dataset
    samples = load_oracle_dataset("runs/leaderboard/oracle_Object_test.hdf5")
    samples[0]["labels"], samples[0]["candidate_encodings"], samples[0]["attrs"]["type"]
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

FORMAT = "b2ff-oracle-dataset/1"


def group_name(instance: str, seed: int) -> str:
    return f"{instance}__seed{seed}"


def write_sample(
    path: str | Path, instance: str, seed: int, arrays: dict[str, np.ndarray], attrs: dict[str, Any]
) -> None:
    """Add (or replace) one sample. Single writer: the leaderboard's main process."""
    import h5py

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "a") as f:
        f.attrs["format"] = FORMAT
        name = group_name(instance, seed)
        if name in f:
            del f[name]
        g = f.create_group(name)
        for k, v in arrays.items():
            g.create_dataset(k, data=v)
        for k, v in attrs.items():
            g.attrs[k] = "" if v is None else v
        f.flush()


def has_sample(path: str | Path, instance: str, seed: int) -> bool:
    import h5py

    path = Path(path)
    if not path.exists():
        return False
    with h5py.File(path, "r") as f:
        return group_name(instance, seed) in f


def load_oracle_dataset(path: str | Path) -> list[dict[str, Any]]:
    """Every sample: its arrays by name (``obs/state``, ``history/state``, ``labels``, ...) and ``attrs``."""
    import h5py

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path} not found: run `b2ff leaderboard` with the oracle rule to create it")
    out = []
    with h5py.File(path, "r") as f:
        for name in sorted(f):
            g = f[name]
            sample: dict[str, Any] = {"attrs": dict(g.attrs)}

            def visit(key: str, obj: Any, sample: dict[str, Any] = sample) -> None:
                if isinstance(obj, h5py.Dataset):
                    sample[key] = obj[()]

            g.visititems(visit)
            out.append(sample)
    return out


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
