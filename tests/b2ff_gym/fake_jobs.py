"""Picklable jobs for the job-pool tests (a test module is not importable by name on spawned workers)."""

from __future__ import annotations

import os


def fake_job(job):
    """(ids, fail_on) -> one row per id; raises on ``fail_on`` (a "kill")."""
    ids, fail_on = job
    if fail_on in ids:
        raise RuntimeError(f"killed at {fail_on}")
    return [{"instance": i, "rule": "r", "seed": 0, "success": i % 2 == 0, "pid": os.getpid()} for i in ids]
