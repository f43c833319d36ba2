"""The one job pool: a killed run restarts without losing or duplicating a record, with 1 and 2 workers,
JSONL-writing or not; one pool kept across rounds; the Ray backend gives the same rows."""

from __future__ import annotations

import json

import fake_jobs
import pytest
from fake_jobs import fake_job

from b2ff_gym.jobs import JobPool, load_done, run_jobs, worker_env


def _key(r):
    return (r["instance"], r["rule"], r["seed"])


def _run(path, ids, fail_on=None, workers=1, backend="process"):
    done = load_done(path, _key)
    todo = [i for i in ids if (i, "r", 0) not in done]
    jobs = [(todo[k : k + 2], fail_on) for k in range(0, len(todo), 2)]
    run_jobs(path, fake_job, jobs, len(todo), workers=workers, desc="t", key=_key, done=done, backend=backend)
    return done


@pytest.mark.parametrize("workers", [1, 2])
def test_resume_after_a_kill_loses_and_duplicates_nothing(tmp_path, workers):
    path = tmp_path / "ep.jsonl"
    with pytest.raises(RuntimeError, match="killed at 7"):
        _run(path, list(range(10)), fail_on=7, workers=workers)
    before = [json.loads(x) for x in path.read_text().splitlines()]
    assert 0 < len(before) < 10 and all(r["instance"] != 7 for r in before)
    with open(path, "a") as f:
        f.write('{"instance": 9, "rule": "r", "se')  # torn last line of a killed writer
    done = _run(path, list(range(10)), workers=workers)
    lines = path.read_text().splitlines()
    ids = sorted(json.loads(x)["instance"] for x in lines)  # every line parses: the torn one was cut
    assert ids == list(range(10))  # each record exactly once
    assert sorted(k[0] for k in done) == list(range(10))


@pytest.mark.parametrize("workers", [1, 2])
def test_without_a_path_rows_reach_on_rows_and_counts_only(tmp_path, workers):
    seen, shown = [], []

    def keep(rows):
        seen.extend(rows)
        return rows

    def counts(rows):
        shown.append(len(rows))
        return {"ok": sum(r["success"] for r in rows)}

    jobs = [([0, 1], None), ([2, 3], None), ([4], None)]
    run_jobs(None, fake_job, jobs, 5, workers=workers, desc="t", on_rows=keep, counts=counts)
    assert sorted(r["instance"] for r in seen) == [0, 1, 2, 3, 4]
    assert sorted(shown) == [1, 2, 2]
    assert list(tmp_path.iterdir()) == []  # nothing written


def test_one_pool_serves_several_rounds_with_the_same_workers():
    with JobPool(2) as pool:
        first = [r for rows in pool.imap(fake_job, [([0], None), ([1], None)]) for r in rows]
        again = [r for rows in pool.imap(fake_job, [([2], None), ([3], None)]) for r in rows]
    assert len({r["pid"] for r in first + again}) <= 2  # spawned once: never more than its two workers
    assert pool._pool is None  # closed by the with block


def test_unknown_backend_is_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match="process, ray"):
        run_jobs(
            tmp_path / "x.jsonl", fake_job, [([1], None)], 1, workers=1, desc="t", key=_key, done={}, backend="dask"
        )
    with pytest.raises(ValueError, match="process, ray"):
        JobPool(1, "dask")


def test_ray_backend_runs_the_same_rows(tmp_path):
    ray = pytest.importorskip("ray")  # installed by .ci/setup (the `ray` extra)
    from ray import cloudpickle

    cloudpickle.register_pickle_by_value(fake_jobs)  # the test module is not importable on Ray's workers
    try:
        done = _run(tmp_path / "ray.jsonl", list(range(5)), workers=1, backend="ray")
    finally:
        cloudpickle.unregister_pickle_by_value(fake_jobs)
        if ray.is_initialized():
            ray.shutdown()
    assert sorted(k[0] for k in done) == list(range(5))
    assert [r["success"] for _, r in sorted(done.items())] == [True, False, True, False, True]


class _Closable:
    def __init__(self):
        self.closed = False

    def close(self):
        self.closed = True


_MADE: list[_Closable] = []


def _env_job(key: str) -> list[dict]:
    env = worker_env(key, lambda: _MADE.append(_Closable()) or _MADE[-1])
    return [{"key": key, "env": id(env)}]


def test_worker_env_is_kept_across_jobs_and_closed_on_another_key_and_at_the_end():
    _MADE.clear()
    with JobPool(1) as pool:  # in-process: the kept env is closed when the jobs end
        rows = [r for rs in pool.imap(_env_job, ["a", "a", "b", "b"]) for r in rs]
    assert rows[0]["env"] == rows[1]["env"] != rows[2]["env"] == rows[3]["env"]
    assert len(_MADE) == 2 and all(e.closed for e in _MADE)


def test_chunk_jobs_keeps_order_caps_the_size_and_gives_every_worker_work():
    from b2ff_gym.jobs import chunk_jobs

    items = list(range(23))
    assert chunk_jobs(items, 1, 8) == [items[0:8], items[8:16], items[16:23]]  # plain chunks of the cap
    parts = chunk_jobs(items, 2, 10)
    assert [x for p in parts for x in p] == items and max(map(len, parts)) == 10
    assert chunk_jobs(list(range(5)), 4, 10) == [[0, 1], [2, 3], [4]]  # ceil(5 / 4) = 2: all workers busy
    assert chunk_jobs([], 2, 10) == []
