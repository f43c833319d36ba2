"""``b2ff collect-demos``: HDF5 round trip, replayable states, noise labels, resume after a kill."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from b2ff_gym.demos import CollectConfig, _plan_attempts, collect_demos, load_demos

TASK = ("Spatial", 0)


def _cfg(out: Path, **kw) -> CollectConfig:
    # LIBERO's standard init states: the replay test starts from them (the default is "sampled")
    return CollectConfig(
        suites=(TASK[0],), tasks=(TASK[1],), n_demos=2, workers=1, out=out, placements="init-states", **kw
    )


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    out = tmp_path_factory.mktemp("demos")
    collect_demos(_cfg(out, noise_levels=(0.0, 0.1)))
    return out


def test_hdf5_layout_and_round_trip(collected, cached_env):
    path = collected / f"{TASK[0]}.hdf5"
    demos = load_demos(path)
    assert sorted(demos) == ["demo_00_00_0", "demo_00_01_0"]
    with h5py.File(path, "r") as f:
        assert f["data"].attrs["n_demos"] == 2 and f["data"].attrs["total"] > 0
    for d in demos.values():
        t = d["attrs"]["num_samples"]
        assert d["actions"].shape == (t, 7) and d["actions"].dtype == np.float32
        assert d["executed_actions"].shape == (t, 7)
        assert d["obs/state"].shape == (t, 16)
        assert d["states"].ndim == 2 and len(d["states"]) == t
        assert d["dones"][-1] and not d["dones"][:-1].any()
        assert (
            d["attrs"]["instruction"]
            == "pick up the black bowl between the plate and the ramekin and place it on the plate"
        )
    clean, noisy = demos["demo_00_00_0"], demos["demo_00_01_0"]
    assert clean["attrs"]["noise_std"] == 0.0 and noisy["attrs"]["noise_std"] == 0.1
    np.testing.assert_array_equal(clean["actions"], clean["executed_actions"])
    arm = noisy["executed_actions"][:, :6] - noisy["actions"][:, :6]
    assert 0.05 < arm[np.abs(noisy["executed_actions"][:, :6]) < 1].std() < 0.15  # DART: label = clean action
    # the recorded states are the ones the executed actions produce (replay from the init state)
    env = cached_env(f"B2FFLibero-{TASK[0]}-v0", obs_mode="state", task_id=TASK[1])
    env.reset(seed=0, options={"init_state_id": 1})
    sim = env.unwrapped.raw_env.env.sim
    for t in range(20):
        np.testing.assert_array_equal(sim.get_state().flatten(), noisy["states"][t])
        env.step(noisy["executed_actions"][t])


def test_plan_refills_failed_init_states():
    cfg = CollectConfig(n_demos=3, noise_levels=(0.0,), refill_noise=0.05, placements="init-states")
    s = lambda ok: {"success": ok}  # noqa: E731
    done = {(0, 0, 0): s(True), (0, 1, 0): s(False)}
    assert [a[:2] for a in _plan_attempts(cfg, "Spatial", 0, done)] == [(2, 0), (3, 0)]  # 2 still missing
    done.update({(0, i, 0): s(i != 1) for i in range(50)})
    plan = _plan_attempts(cfg, "Spatial", 0, done)
    assert plan == []  # 49 successes >= 3
    cfg = CollectConfig(n_demos=50, placements="init-states")
    plan = _plan_attempts(cfg, "Spatial", 0, done)
    assert plan[0][:3] == (1, 1, 0.05)  # pass 1 retries the failed init state first, with noise


@pytest.mark.slow
@pytest.mark.ci_slow
def test_killed_collection_resumes_to_the_same_demos(collected, tmp_path):
    """SIGKILL the CLI once the first demo is on disk; every file left is readable; a rerun ends
    with exactly the demos of an uninterrupted run."""
    out = tmp_path / "resumed"
    cmd = [
        sys.executable,
        "-m",
        "b2ff_gym.cli",
        "collect-demos",
        "--suites",
        TASK[0],
        "--tasks",
        str(TASK[1]),
        "--n-demos",
        "2",
        "--workers",
        "1",
        "--noise-levels",
        "0",
        "0.1",
        "--out",
        str(out),
        "--placements",
        "init-states",
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    shards = out / "shards" / TASK[0]
    t0 = time.time()
    while not list(shards.glob("*.json")) and time.time() - t0 < 120:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    for p in shards.glob("*.hdf5"):
        with h5py.File(p, "r") as f:  # complete or absent, never half-written
            assert len(f.keys()) == 1
    assert not (out / f"{TASK[0]}.hdf5").exists() or h5py.File(out / f"{TASK[0]}.hdf5", "r")
    collect_demos(_cfg(out, noise_levels=(0.0, 0.1)))
    a, b = load_demos(collected / f"{TASK[0]}.hdf5"), load_demos(out / f"{TASK[0]}.hdf5")
    assert a.keys() == b.keys()
    for k in a:
        for name in ("actions", "executed_actions", "states", "obs/state", "obs/object_state"):
            np.testing.assert_array_equal(a[k][name], b[k][name])


def test_collecting_one_task_keeps_the_other_tasks_in_the_suite_file(collected, tmp_path):
    """Recollecting (or adding) one task into a directory that holds another task's shards rebuilds the
    suite file with both: ``--tasks 1`` must not drop task 0's demos from ``<out>/<suite>.hdf5``."""
    import shutil

    out = tmp_path / "more"
    shutil.copytree(collected / "shards", out / "shards")
    one_more = dict(tasks=(TASK[1] + 1,), n_demos=1, workers=1, out=out, placements="init-states")
    collect_demos(CollectConfig(suites=(TASK[0],), **one_more))
    with h5py.File(out / f"{TASK[0]}.hdf5", "r") as f:
        tasks = sorted(int(g.attrs["task_id"]) for g in f["data"].values())
    assert tasks == [TASK[1], TASK[1], TASK[1] + 1]


def test_sampled_placements_keep_the_standard_init_states_held_out(tmp_path, cached_env, collected):
    """``placements="sampled"``: demos start from fresh seeded LIBERO placements (not one of the 50
    standard init states), reproducibly; the two modes never mix in one output dir."""
    from b2ff_gym.demos import PLACEMENT_SEED_BASE

    env = cached_env(f"B2FFLibero-{TASK[0]}-v0", obs_mode="state", task_id=TASK[1])
    a, info = env.reset(seed=0, options={"placement_seed": 7})
    b, _ = env.reset(seed=0, options={"placement_seed": 7})
    c, _ = env.reset(seed=0, options={"placement_seed": 8})
    s, _ = env.reset(seed=0, options={"init_state_id": 7})
    assert info["placement_seed"] == 7 and info["init_state_id"] is None
    np.testing.assert_array_equal(a["object_state"], b["object_state"])
    assert not np.allclose(a["object_state"], c["object_state"])
    assert not np.allclose(a["object_state"], s["object_state"])
    with pytest.raises(ValueError, match="exclude each other"):
        env.reset(options={"placement_seed": 1, "init_state_id": 1})
    with pytest.raises(ValueError, match="placement_seed -1"):
        env.reset(options={"placement_seed": -1})
    one = dict(suites=(TASK[0],), tasks=(TASK[1],), n_demos=1, workers=1, out=tmp_path)
    collect_demos(CollectConfig(**one))  # the default: sampled
    d = load_demos(tmp_path / f"{TASK[0]}.hdf5")
    (only,) = d.values()
    assert only["attrs"]["placement_seed"] == PLACEMENT_SEED_BASE
    # no training demo starts from an evaluation init state: its first state is none of the 50 standard ones
    from b2ff_gym._libero import init_states

    standard = init_states(env.unwrapped.suite.libero_name, TASK[1])
    start = only["states"][0]
    assert standard.shape[1] == start.shape[0]
    # the objects' x, y (their free joints' qpos): objects settle vertically during reset, not sideways.
    # Standard init states differ from each other by >= 1 cm here, a sampled placement by ~1.6 cm.
    m = env.unwrapped.raw_env.env.sim.model
    xy = np.ravel([[1 + m.jnt_qposadr[j], 2 + m.jnt_qposadr[j]] for j in range(m.njnt) if m.jnt_type[j] == 0])
    gap = lambda x: np.abs(standard[:, xy] - x[xy]).max(axis=1)  # noqa: E731  (state = [time, qpos, qvel])
    assert len(xy) >= 2 and gap(start).min() > 5e-3  # no standard init state within 5 mm
    # the check can fail: a demo collected from init state 1 starts there
    (from_std,) = [d for d in load_demos(collected / f"{TASK[0]}.hdf5").values() if d["attrs"]["init_state_id"] == 1]
    assert gap(from_std["states"][0]).argmin() == 1 and gap(from_std["states"][0]).min() < 1e-3
    with pytest.raises(ValueError, match="other placement mode"):
        collect_demos(CollectConfig(**one, placements="init-states"))


def test_sampled_placement_on_a_fixture_and_no_leak_into_standard_episodes(cached_env, tree_equal):
    """Objects placed on fixtures (libero_spatial 7: a bowl on the stove) land there, as in LIBERO's
    own init states, not at the fixture's offset counted twice (a bug seen here: the bowl ended next to
    the robot base, and the expert failed 0/54); and a sampled episode's fixture placement does not
    leak into later standard-init-state episodes of the same env."""
    env = cached_env("B2FFLibero-Spatial-v0", obs_mode="state", task_id=7)
    std, _ = env.reset(seed=0, options={"init_state_id": 0})
    for seed in (100001, 100002):
        o, _ = env.reset(seed=0, options={"placement_seed": seed})
        assert np.linalg.norm(o["object_state"][:2] - std["object_state"][:2]) < 0.06  # bowl_1: on the stove
    again, _ = env.reset(seed=0, options={"init_state_id": 0})
    assert tree_equal(std, again)


def test_demo_physics_is_checked_and_recorded_per_attempt(tmp_path):
    from b2ff_gym.demos import CollectConfig, _plan_attempts, _round_jobs

    with pytest.raises(ValueError, match="physics 'rk4' is not one of exact, split"):
        _plan_attempts(CollectConfig(physics="rk4"), "Goal", 0, {})
    cfg = CollectConfig(suites=("Goal",), tasks=(0,), n_demos=2, out=tmp_path, physics="split")
    jobs = _round_jobs(cfg, "Goal", [0])
    assert jobs and all(j["physics"] == "split" for j in jobs)
    shards = tmp_path / "shards" / "Goal"
    shards.mkdir(parents=True)
    (shards / "demo_00_000_p0.json").write_text(
        '{"task_id": 0, "init_state_id": 0, "attempt": 0, "success": true, "placement_seed": null}'
    )  # an attempt from before the option: exact's
    with pytest.raises(ValueError, match="physics=exact, not 'split'"):
        _round_jobs(cfg, "Goal", [0])
