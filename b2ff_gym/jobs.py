"""The one resumable job pool: parallel workers (a spawn process pool, or Ray) whose rows are saved as
each job returns, so a killed run restarts from what it has.

A job is a picklable argument of ``worker`` (a module-level function) returning a list of row dicts.
``run_jobs`` appends them, flushed and fsynced, to a JSONL file (``load_done`` gives the finished keys
on restart), or, with ``path=None``, leaves saving to the worker (HDF5 shards with a JSON sidecar
written last, as the demo and takeover collections do) and only runs, counts and shows progress.

Backends: ``process`` (``multiprocessing`` spawn pool, one env per worker process; in-process for one
worker) and ``ray`` (``pip install ray``; ``ray.init()`` joins a running cluster if ``RAY_ADDRESS`` is
set, else starts a local one with ``workers`` CPUs) for users who outgrow one machine.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
from collections import Counter
from collections.abc import Callable, Hashable, Iterator, Sequence
from pathlib import Path
from typing import Any, TypeVar

from tqdm import tqdm

Row = dict[str, Any]
Key = Callable[[Row], Hashable]
BACKENDS = ("process", "ray")


T = TypeVar("T")


def chunk_jobs(items: Sequence[T], workers: int, cap: int) -> list[list[T]]:
    """``items`` in consecutive chunks of at most ``cap``, and of ceil(len / workers) when that is smaller, so
    that every worker gets work and results land often (a worker keeps its env while its chunks stay on one
    task). ``workers=1``: plain chunks of ``cap``."""
    size = min(cap, max(1, -(-len(items) // max(1, workers))))
    return [list(items[k : k + size]) for k in range(0, len(items), size)]


def load_done(path: Path, key: Key) -> dict[Hashable, Row]:
    """Finished rows of ``path`` by ``key(row)`` (a later line wins; a torn last line is ignored)."""
    done: dict[Hashable, Row] = {}
    if path.exists():
        for line in path.read_text().splitlines():
            if line.strip():
                try:
                    r = json.loads(line)
                except json.JSONDecodeError:  # killed mid-write: that row reruns
                    continue
                done[key(r)] = r
    return done


_WORKER_ENVS: dict[Hashable, Any] = {}  # this process's env, kept across its jobs


def worker_env(key: Hashable, make: Callable[[], Any]) -> Any:
    """This worker process's env for ``key``: made once and kept for its next jobs (a model build costs
    2-5 s; every episode starts from a reset, so a kept env gives the same rows as a new one). Another
    key closes the kept env first: one env per worker. In-process runs close it when their jobs end."""
    if key not in _WORKER_ENVS:
        close_worker_envs()
        _WORKER_ENVS[key] = make()
    return _WORKER_ENVS[key]


def close_worker_envs() -> None:
    """Close this process's kept worker envs (``worker_env``)."""
    while _WORKER_ENVS:
        _WORKER_ENVS.popitem()[1].close()


def _drop_torn_tail(path: Path) -> None:
    """Cut a last line without its newline (a writer killed mid-line), so appended rows stay whole."""
    if not path.exists() or path.stat().st_size == 0:
        return
    data = path.read_bytes()
    if data.endswith(b"\n"):
        return
    with open(path, "r+b") as f:
        f.truncate(data.rfind(b"\n") + 1)


class JobPool:
    """Workers that run jobs and yield their rows as each finishes (unordered).

    Started on the first ``imap`` with work and kept until ``close`` (or the end of a ``with`` block), so
    a caller that plans its jobs in rounds (each round from the results of the last) spawns once.
    """

    def __init__(self, workers: int = 1, backend: str = "process") -> None:
        if backend not in BACKENDS:
            raise ValueError(f"backend {backend!r} is not one of {', '.join(BACKENDS)}")
        self.workers, self.backend = max(1, int(workers)), backend
        self._pool: Any = None
        self._ray_started = False

    def __enter__(self) -> JobPool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def imap(self, worker: Callable[[Any], list[Row]], jobs: list[Any]) -> Iterator[list[Row]]:
        if not jobs:
            return
        if self.backend == "ray":
            yield from self._ray(worker, jobs)
        elif self.workers == 1:  # in-process: simplest to debug, no spawn cost
            try:
                for j in jobs:
                    yield worker(j)
            finally:
                close_worker_envs()
        else:
            self._pool = self._pool or mp.get_context("spawn").Pool(self.workers)
            yield from self._pool.imap_unordered(worker, jobs)

    def _ray(self, worker: Callable[[Any], list[Row]], jobs: list[Any]) -> Iterator[list[Row]]:
        try:
            import ray
        except ImportError as err:
            raise ImportError("--backend ray needs Ray: pip install 'ray>=2.9'") from err
        if not ray.is_initialized():
            self._ray_started = True
            if os.environ.get("RAY_ADDRESS"):
                ray.init(log_to_driver=False)
            else:
                ray.init(num_cpus=self.workers, include_dashboard=False, log_to_driver=False)
        remote = ray.remote(num_cpus=1)(worker)
        pending = [remote.remote(j) for j in jobs]
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            yield ray.get(ready[0])

    def close(self) -> None:
        if self._pool is not None:
            self._pool.terminate()  # as the Pool context manager does on exit
            self._pool = None
        if self._ray_started:
            import ray

            ray.shutdown()
            self._ray_started = False


def run_jobs(
    path: Path | None,
    worker: Callable[[Any], list[Row]],
    jobs: list[Any],
    total: int,
    *,
    desc: str,
    workers: int = 1,
    backend: str = "process",
    pool: JobPool | None = None,
    key: Key | None = None,
    done: dict[Hashable, Row] | None = None,
    on_rows: Callable[[list[Row]], list[Row]] | None = None,
    progress: Callable[[list[Row]], int] = len,
    counts: Callable[[list[Row]], dict[str, int]] | None = None,
    unit: str = "ep",
) -> None:
    """Run ``jobs`` (``total`` units of work) on ``pool`` (default: a new one of ``workers``/``backend``).

    With a ``path``, each job's rows are appended to it, and to ``done`` under ``key(row)``, as the job
    returns. ``on_rows`` may store side outputs and returns the rows to write (e.g. pops non-JSON
    arrays); it runs before the rows are written, so a side output exists for every written row.
    ``progress`` counts a job's rows in the units of ``total`` (default: rows); ``counts`` gives numbers
    summed over the run and shown beside the bar (e.g. ``{"ok": 3, "failed": 1}``).
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend {backend!r} is not one of {', '.join(BACKENDS)}")
    if total == 0 or not jobs:
        return
    own = pool is None
    pool = pool or JobPool(workers, backend)
    f = None
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        _drop_torn_tail(path)
        f = open(path, "a")  # noqa: SIM115 (closed in finally, with the pool)
    shown: Counter[str] = Counter()
    bar = tqdm(total=total, desc=desc, unit=unit)
    try:
        for rows in pool.imap(worker, jobs):
            if on_rows is not None:
                rows = on_rows(rows)
            if f is not None:
                for r in rows:
                    f.write(json.dumps(r) + "\n")
                    if done is not None and key is not None:
                        done[key(r)] = r
                f.flush()
                os.fsync(f.fileno())
            bar.update(progress(rows))
            if counts is not None:
                shown.update(counts(rows))
                bar.set_postfix(dict(shown))
    finally:
        bar.close()
        if f is not None:
            f.close()
        if own:
            pool.close()
