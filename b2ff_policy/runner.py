"""Resumable per-episode JSONL runs over parallel workers: a process pool, or Ray (issue 5, sec. 5).

Every finished episode is one JSON line, flushed and fsynced as its job returns, so a killed run
restarts from the lines it has: ``load_done`` gives the finished keys, ``run_jobs`` runs the rest.
A job is a picklable argument of ``worker`` (a module-level function) returning a list of row dicts.

Backends: ``process`` (default: ``multiprocessing`` spawn pool, one env per worker process) and
``ray`` (``pip install ray``; ``ray.init()`` joins a running cluster if ``RAY_ADDRESS`` is set, else
starts a local one with ``workers`` CPUs) for users who outgrow one machine.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
from collections.abc import Callable, Hashable, Iterator
from pathlib import Path
from typing import Any

from tqdm import tqdm

Key = Callable[[dict[str, Any]], Hashable]
BACKENDS = ("process", "ray")


def load_done(path: Path, key: Key) -> dict[Hashable, dict[str, Any]]:
    """Finished episodes of ``path`` by ``key(row)`` (a later line wins; a torn last line is ignored)."""
    done: dict[Hashable, dict[str, Any]] = {}
    if path.exists():
        for line in path.read_text().splitlines():
            if line.strip():
                try:
                    r = json.loads(line)
                except json.JSONDecodeError:  # killed mid-write: that episode reruns
                    continue
                done[key(r)] = r
    return done


def _drop_torn_tail(path: Path) -> None:
    """Cut a last line without its newline (a writer killed mid-line), so appended rows stay whole."""
    if not path.exists() or path.stat().st_size == 0:
        return
    data = path.read_bytes()
    if data.endswith(b"\n"):
        return
    with open(path, "r+b") as f:
        f.truncate(data.rfind(b"\n") + 1)


def _process_results(worker: Callable, jobs: list[Any], workers: int) -> Iterator[list[dict[str, Any]]]:
    if workers <= 1:  # in-process: simplest to debug, no spawn cost
        for j in jobs:
            yield worker(j)
        return
    with mp.get_context("spawn").Pool(workers) as pool:
        yield from pool.imap_unordered(worker, jobs)


def _ray_results(worker: Callable, jobs: list[Any], workers: int) -> Iterator[list[dict[str, Any]]]:
    try:
        import ray
    except ImportError as err:
        raise ImportError("--backend ray needs Ray: pip install 'ray>=2.9'") from err
    started = not ray.is_initialized()
    if started:
        if os.environ.get("RAY_ADDRESS"):
            ray.init(log_to_driver=False)
        else:
            ray.init(num_cpus=max(1, workers), include_dashboard=False, log_to_driver=False)
    try:
        remote = ray.remote(num_cpus=1)(worker)
        pending = [remote.remote(j) for j in jobs]
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            yield ray.get(ready[0])
    finally:
        if started:
            ray.shutdown()


def run_jobs(
    path: Path,
    worker: Callable[[Any], list[dict[str, Any]]],
    jobs: list[Any],
    total: int,
    *,
    workers: int,
    desc: str,
    key: Key,
    done: dict[Hashable, dict[str, Any]],
    backend: str = "process",
    on_rows: Callable[[list[dict[str, Any]]], list[dict[str, Any]]] | None = None,
    progress: Callable[[list[dict[str, Any]]], int] = len,
    unit: str = "ep",
) -> None:
    """Run ``jobs`` and append their rows to ``path`` (and to ``done``) as each job returns.

    ``on_rows`` may store side outputs and returns the rows to write (e.g. pops non-JSON arrays); it
    runs before the rows are written, so a side output exists for every written row. ``progress``
    counts a job's rows in the units of ``total`` (default: rows).
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend {backend!r} is not one of {', '.join(BACKENDS)}")
    if total == 0:
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    _drop_torn_tail(path)
    results = _ray_results if backend == "ray" else _process_results
    with open(path, "a") as f:
        bar = tqdm(total=total, desc=desc, unit=unit)
        for rows in results(worker, jobs, workers):
            if on_rows is not None:
                rows = on_rows(rows)
            for r in rows:
                f.write(json.dumps(r) + "\n")
                done[key(r)] = r
            f.flush()
            os.fsync(f.fileno())
            bar.update(progress(rows))
        bar.close()
