"""The candidate oracle's dataset: counterfactual per-candidate success labels with their recovery
context (o_f, H_f, C_f and encodings), the learned selector's supervision (paper App. D).

One HDF5 file per (suite, split), one group per (instance, seed): arrays from
``oracle_context`` plus attrs (instance id, suite, task, failure type/bin, seed, policy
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

import dataclasses
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from b2ff_policy.protocol import encode_many
from b2ff_policy.runs import row_key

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


@dataclasses.dataclass
class SampleStore:
    """How a board stores its label samples: each oracle row that carries a ``_context`` (``oracle_context``)
    becomes a sample of ``out/oracle_<suite>_<split>.hdf5`` once every draw it holds has finished.

    Every draw of a context shares o_f, H_f, C_f (noise from the trigger): one sample holds them all
    (``oracle_draws``). With noise from the start (``per_draw_contexts``) each draw is a context of its own."""

    out: Path
    split: str
    oracle_draws: tuple[int, ...]  # the draws the oracle runs in
    per_draw_contexts: bool
    draw_noise: str  # the draws' noise label (``draws.noise_label``)
    init_states: dict[str, int]  # instance id -> its init state
    done: dict[tuple, dict[str, Any]]  # the rows finished before this session (keyed by ``runs.row_key``)

    def path(self, suite: str) -> Path:
        return self.out / f"oracle_{suite}_{self.split}.hdf5"

    def lacking(self, suite: str, instance: str, seed: int, have: list[int]) -> list[int]:
        """Of the draws ``have`` (finished oracle rows with labels), those whose sample is missing or lacks
        draws: rerunning one of them gives the context again."""
        return [
            j
            for j in (have if self.per_draw_contexts else have[:1])
            if not has_sample(
                self.path(suite),
                instance,
                seed,
                draw=j if self.per_draw_contexts else None,
                draws=1 if self.per_draw_contexts else len(self.oracle_draws),
            )
        ]

    def store(self, rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
        """Pop each row's ``_context`` and write the samples complete with these rows (``jobs.run_jobs``'s
        ``on_rows``); returns the rows."""
        new = {row_key(x): x for x in rows}
        written: set[tuple] = set()
        for r in rows:
            ctx = r.pop("_context", None)
            if ctx is None:
                continue
            own = (r["draw"],) if self.per_draw_contexts else tuple(self.oracle_draws)
            sample = (r["instance"], own[0] if self.per_draw_contexts else None)
            if sample in written:
                continue
            written.add(sample)

            def got(rule: str, j: int, r: dict = r) -> dict | None:
                k = (r["policy"], r["instance"], rule, r["seed"], j)
                return new.get(k) or self.done.get(k)

            oracle_rows = [got(r["rule"], j) for j in own]
            nofix_rows = [got("no-fix", j) for j in own]
            if any(x is None or len(x["labels"]) != len(r["labels"]) for x in oracle_rows):
                continue  # a draw is missing (an interrupted run): the next run completes the sample
            ctx = dict(ctx)
            ctx["labels"] = np.asarray(oracle_rows[0]["labels"], bool)  # draw 0's (or this draw's)
            ctx["draw_labels"] = np.asarray([x["labels"] for x in oracle_rows], bool).reshape(len(own), -1)
            ctx["draws"] = np.asarray(own, np.int64)
            if all(x is not None for x in nofix_rows):
                ctx["no_fix_draws"] = np.asarray([x["success"] for x in nofix_rows], bool)
            attrs = {
                "no_fix_success": "" if nofix_rows[0] is None else bool(nofix_rows[0]["success"]),
                "instance": r["instance"] if not self.per_draw_contexts else context_id(r["instance"], own[0]),
                "source_instance": r["instance"],
                "draw": own[0] if self.per_draw_contexts else -1,  # -1: the sample holds every draw
                "draw_noise": self.draw_noise,
                "suite": r["suite"],
                "task_id": r["task_id"],
                "type": r["type"],
                "bin": r["bin"],
                "seed": r["seed"],
                "policy": r["policy"],
                "policy_sha": r["policy_sha"],
                "init_state_id": self.init_states[r["instance"]],
                "physics": r.get("physics", "exact"),
            }
            write_sample(
                self.path(r["suite"]),
                r["instance"],
                r["seed"],
                ctx,
                attrs,
                draw=own[0] if self.per_draw_contexts else None,
            )
        return rows


def oracle_context(ctx: Any, labels: list[bool], steps: list[int]) -> dict[str, np.ndarray]:
    """The recovery context and per-candidate labels as arrays: the learned selector's training
    sample (o_f, H_f, C_f, their encodings in the policy's frozen space; success of each candidate)."""
    pol = ctx.policy
    out: dict[str, np.ndarray] = {
        "f": np.asarray(ctx.f, np.int64),
        "labels": np.asarray(labels, bool),
        "candidate_sim_steps": np.asarray(steps, np.int64),
        "candidate_offsets": np.asarray([c.offset for c in ctx.candidates], np.int64),
        "candidate_indices": np.asarray([c.index for c in ctx.candidates], np.int64),
        "candidate_encodings": ctx.encodings(),
        "obs_encoding": np.asarray(pol.encode(ctx.obs), np.float32),
        "history_encodings": encode_many(pol, list(ctx.history)),
    }
    payloads = [c.milestone.payload for c in ctx.candidates]
    if isinstance(payloads[0], dict):  # a dict payload: one array per field (candidate_payloads/<field>)
        for k in payloads[0]:
            out[f"candidate_payloads/{k}"] = np.stack([np.asarray(p[k]) for p in payloads])
    else:
        out["candidate_payloads"] = np.stack([np.asarray(p) for p in payloads])
    for k, v in ctx.obs.items():
        out[f"obs/{k}"] = np.asarray(v)
        out[f"history/{k}"] = np.stack([np.asarray(o[k]) for o in ctx.history])
    return out
