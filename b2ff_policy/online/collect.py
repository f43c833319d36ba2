"""``b2ff calibrate-trigger``: the policy's nominal rollouts on sampled placements, then the calibration.

Rollout r of a task starts from LIBERO's own placement sampler with seed ``CALIBRATION_SEED_BASE + r``
(disjoint from the demos' and the takeovers' seeds), never from the 50 standard init states (they
measure false triggers) nor from a ``test`` instance (those replay standard init states). Each rollout's
proprio states at the decision points and its executed chunks go to a resumable JSONL; the successful
ones calibrate the trigger (``calibration.py``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from b2ff_gym.jobs import chunk_jobs, load_done, run_jobs
from b2ff_gym.physics import PHYSICS
from b2ff_gym.suites import get_suite, num_tasks
from b2ff_policy.online.calibration import CalibrationConfig, calibrate_suite, save
from b2ff_policy.online.metrics import Trajectory
from b2ff_policy.policies import PolicySpec, fingerprint, make_policy, resolve_factory
from b2ff_policy.protocol import env_kwargs
from b2ff_policy.rollout import EpisodeHooks, as_policy, check_chunk_length, run_episode, start_episode
from b2ff_policy.runs import one_torch_thread

CALIBRATION_SEED_BASE = 300_000  # rollout r of every task: sampled placement seed CALIBRATION_SEED_BASE + r


@dataclasses.dataclass(frozen=True)
class CalibrateTriggerConfig:
    """Calibrate the online trigger (App. B.2) on a policy's successful nominal rollouts."""

    policy: str = "reference"  # policy spec (b2ff_policy.policies); its fingerprint binds the calibration
    suites: tuple[str, ...] = ("Object", "Spatial", "Goal", "Long")  # suites to calibrate
    rollouts: int = 12  # nominal rollouts per task, placements CALIBRATION_SEED_BASE + 0 .. rollouts-1
    workers: int = 2  # processes, one env each
    runs: Path = Path("runs/trigger_calibration/rollouts.jsonl")  # the rollouts (resumable)
    out: Path = Path("runs/trigger_calibration/calibration")  # the calibration dir (other suites there are kept)
    calibration: CalibrationConfig = CalibrationConfig()
    # the simulator's physics: exact (bitwise LIBERO's) | split (~2x faster, not the same bits: README
    # "Physics"); a calibration is used on boards of either, and records which it was made on
    physics: str = "exact"


class _Record(EpisodeHooks):
    """obs["state"] at each decision point and the chunk executed from it."""

    def __init__(self, obs: Any) -> None:
        self.states = [np.asarray(obs["state"], np.float64)]
        self.chunks: list[np.ndarray] = []

    def on_chunk(self, chunk: np.ndarray, obs: Any, info: dict[str, Any]) -> bool:
        self.chunks.append(np.asarray(chunk, np.float64))
        return False

    def on_decision(self, obs: Any, info: dict[str, Any]) -> None:
        self.states.append(np.asarray(obs["state"], np.float64))


def rollout_options(task: int, r: int) -> dict[str, Any]:
    """Reset options of calibration rollout ``r`` of ``task``: a sampled placement only."""
    return {"task_id": task, "placement_seed": CALIBRATION_SEED_BASE + r}


def _run_task(job: tuple[str, str, int, list[int], str]) -> list[dict[str, Any]]:
    from b2ff_gym.env import B2FFLiberoEnv

    one_torch_thread()
    spec, suite, task, rs, physics = job
    policy = make_policy(spec, suite)
    env = B2FFLiberoEnv(suite, task_id=task, physics=physics, **env_kwargs(policy))
    check_chunk_length(env, policy)
    runner = as_policy(policy)
    rows = []
    for r in rs:
        t0 = time.perf_counter()
        obs, info = start_episode(env, runner, rollout_options(task, r), seed=r)
        rec = _Record(obs)
        ep = run_episode(env, runner, obs, info, hooks=rec)
        rows.append(
            {
                "policy": PolicySpec.parse(spec).label(suite),
                "policy_sha": fingerprint(policy)["sha"],
                "suite": suite,
                "task_id": task,
                "rollout": r,
                "placement_seed": CALIBRATION_SEED_BASE + r,
                "success": ep.success,
                "steps": ep.sim_steps,
                "error": ep.error,
                "states": np.round(np.stack(rec.states), 6).tolist(),
                "chunks": np.round(np.stack(rec.chunks), 6).tolist() if rec.chunks else [],
                "seconds": round(time.perf_counter() - t0, 3),
                "physics": physics,
            }
        )
    env.close()
    return rows


def _key(r: dict[str, Any]) -> tuple:
    return (r["policy"], r["suite"], r["task_id"], r["rollout"])


def trajectories(rows: list[dict[str, Any]]) -> list[Trajectory]:
    """The successful rollouts as metric trajectories (the states each chunk led to: one more than chunks)."""
    out = []
    for r in rows:
        if r["success"] and not r["error"] and r["chunks"]:
            out.append(Trajectory(int(r["task_id"]), np.asarray(r["states"]), np.asarray(r["chunks"])))
    return out


def calibrate_trigger(cfg: CalibrateTriggerConfig) -> Path:

    cfg.calibration.validate()
    if cfg.rollouts < cfg.calibration.folds:
        raise ValueError(f"rollouts must be >= folds ({cfg.calibration.folds}), got {cfg.rollouts}")
    spec = PolicySpec.parse(cfg.policy)
    resolve_factory(spec.target)  # an unknown policy fails here, not in every worker
    if cfg.physics not in PHYSICS:
        raise ValueError(f"physics {cfg.physics!r} is not one of {', '.join(PHYSICS)}")
    done = load_done(cfg.runs, _key)
    other = sorted({r.get("physics", "exact") for r in done.values()} - {cfg.physics})
    if other:
        raise ValueError(
            f"{cfg.runs} holds rollouts made with physics={other[0]}, not {cfg.physics}: use another --runs file"
        )
    jobs = []
    for s in cfg.suites:
        name = get_suite(s).name
        for t in range(num_tasks(name)):
            todo = [r for r in range(cfg.rollouts) if (spec.label(name), name, t, r) not in done]
            jobs += [(cfg.policy, name, t, part, cfg.physics) for part in chunk_jobs(todo, 1, 4)]
    total = sum(len(j[3]) for j in jobs)
    ok = lambda rows: {"ok": sum(r["success"] for r in rows), "failed": sum(not r["success"] for r in rows)}  # noqa: E731
    run_jobs(
        cfg.runs,
        _run_task,
        jobs,
        total,
        workers=cfg.workers,
        desc="calibration rollouts",
        key=_key,
        done=done,
        counts=ok,
    )
    digest = hashlib.sha256(cfg.runs.read_bytes()).hexdigest()[:16] if cfg.runs.exists() else None
    cals = []
    for s in cfg.suites:
        name = get_suite(s).name
        sha = fingerprint(make_policy(cfg.policy, name))["sha"]
        rows = [
            r
            for r in done.values()
            if r["policy"] == spec.label(name) and r["suite"] == name and r["rollout"] < cfg.rollouts
        ]
        stale = sorted({r["policy_sha"] for r in rows} - {sha})
        if stale:
            raise ValueError(
                f"{cfg.runs} holds {name} rollouts of policy version(s) {', '.join(stale)}, not this one ({sha}): "
                "use another --runs file"
            )
        trajs = trajectories(rows)
        meta = {
            "policy": spec.label(name),
            "policy_sha": sha,
            "source": "the policy's nominal rollouts on sampled placements",
            "placement_seeds": [CALIBRATION_SEED_BASE, CALIBRATION_SEED_BASE + cfg.rollouts],
            "rollouts": len(rows),
            "successful": len(trajs),
            "rollouts_file": str(cfg.runs),
            "rollouts_sha": digest,
            "physics": cfg.physics,
            "command": " ".join(sys.argv),
        }
        cal = calibrate_suite(name, trajs, cfg.calibration, meta)
        cals.append(cal)
        th = ", ".join(f"{m} {cal.thresholds[m]:.3g}" for m in cal.enabled)
        print(f"{name}: {len(trajs)} of {len(rows)} rollouts successful; enabled {th}")
    out = save(cals, cfg.out, cfg.calibration)
    print(f"trigger calibration: {out}")
    return out
