"""The benchmark scripts' resumable JSONL runner: ``b2ff_policy.runner`` (one implementation)."""

from b2ff_policy.runner import load_done, run_jobs

__all__ = ["load_done", "run_jobs"]
