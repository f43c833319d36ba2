"""Resumable per-episode JSONL runs over a process pool (shared by the benchmark scripts).

Every finished episode is one JSON line, flushed and fsynced as its job returns, so a killed run
restarts from the lines it has: ``load_done`` gives the finished keys, ``run_jobs`` runs the rest.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
from collections.abc import Callable, Hashable
from pathlib import Path
from typing import Any

from tqdm import tqdm

Key = Callable[[dict[str, Any]], Hashable]


def load_done(path: Path, key: Key) -> dict[Hashable, dict[str, Any]]:
    """Finished episodes of ``path`` by ``key(row)`` (a later line wins)."""
    done: dict[Hashable, dict[str, Any]] = {}
    if path.exists():
        for line in path.read_text().splitlines():
            if line.strip():
                r = json.loads(line)
                done[key(r)] = r
    return done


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
) -> None:
    """Run ``jobs`` (each returns a list of episode rows) on a spawn pool; append rows to ``path``."""
    if total == 0:
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as f, mp.get_context("spawn").Pool(workers) as pool:
        bar = tqdm(total=total, desc=desc, unit="ep")
        for rows in pool.imap_unordered(worker, jobs):
            for r in rows:
                f.write(json.dumps(r) + "\n")
                done[key(r)] = r
            f.flush()
            os.fsync(f.fileno())
            bar.update(len(rows))
        bar.close()
