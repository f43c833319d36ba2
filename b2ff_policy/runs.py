"""What a run's rows are and how they reproduce, below every module that runs or reads them.

``row_key`` is a row's identity in ``episodes.jsonl``; ``one_torch_thread`` / ``single_torch_thread``
pin the float results of a network (workers, replays, offline scoring); ``machine`` says where rows
were made: rows repeat bit for bit on one machine, not across machines (Torch and MuJoCo dispatch to
CPU-specific kernels and a chaotic episode amplifies the last bit), so boards from two machines are
compared over noise draws, not row by row.
"""

from __future__ import annotations

import contextlib
import functools
import platform
from collections.abc import Iterator
from typing import Any


def row_key(r: dict[str, Any]) -> tuple:
    """A board row's identity in ``episodes.jsonl``: (policy label, instance, rule, seed, draw); a row
    without a draw (written before draws existed) is draw 0."""
    return (r["policy"], r["instance"], r["rule"], r["seed"], int(r.get("draw", 0)))


def set_torch_threads(n: int) -> int | None:
    """``n`` intra-op torch threads (where torch is installed); returns the count before, or None."""
    try:
        import torch
    except ImportError:
        return None
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    return before


def one_torch_thread() -> int | None:
    """One intra-op torch thread (where torch is installed); returns the count before, or None.

    Workers share the cores, and the thread count changes a network's float results in their last bits
    (the reduction order), which can change an episode: every run that must reproduce a row (workers,
    the qualitative replays) runs with one thread."""
    return set_torch_threads(1)


@contextlib.contextmanager
def single_torch_thread() -> Iterator[None]:
    """``one_torch_thread`` for a block (or, as a decorator, a call), then the count before it."""
    before = one_torch_thread()
    try:
        yield
    finally:
        if before is not None:
            import torch

            torch.set_num_threads(before)


@functools.cache
def machine() -> dict[str, str]:
    """The CPU model and the SIMD capability torch dispatches to (``torch.backends.cpu``), for the rows."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), cpu)
    except OSError:
        pass
    try:
        import torch

        simd = str(torch.backends.cpu.get_cpu_capability())
    except (ImportError, AttributeError):
        simd = "unknown (no torch)"
    return {"cpu": cpu, "simd": simd}


def outcome(row: dict[str, Any], ignore: tuple[str, ...] = ("policy",)) -> dict[str, Any]:
    """A row without its timings (``*seconds``) and ``ignore``d keys (by default the policy's label: the same
    model served remotely has another spec): what must repeat when only the transport changes."""
    return {k: v for k, v in row.items() if not k.endswith("seconds") and k not in ignore}


def row_differences(a: dict[tuple, dict], b: dict[tuple, dict]) -> list[str]:
    """Where two boards' rows (by (instance, rule, seed, draw)) differ in their ``outcome``: one line each."""

    def by_key(rows: dict[tuple, dict]) -> dict[tuple, dict]:
        return {k[1:]: outcome(r) for k, r in rows.items()}

    x, y = by_key(a), by_key(b)
    out = [f"{k}: only in the first" for k in x.keys() - y.keys()]
    out += [f"{k}: only in the second" for k in y.keys() - x.keys()]
    for k in sorted(x.keys() & y.keys(), key=str):
        diff = sorted(f for f in x[k].keys() | y[k].keys() if x[k].get(f) != y[k].get(f))
        if diff:
            out.append(f"{k}: {', '.join(diff)}")
    return out
