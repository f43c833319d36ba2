"""``b2ff collect-takeovers``: expert-takeover demos from the reference policy's own mistakes.

The scripted demos never show a missed grasp, so a policy that closes its fingers on air carries on as
if holding (measured on Goal). Here the *policy* drives, and the scripted expert takes over from states
the policy itself reached: intervention-style DAgger (HG-DAgger, Kelly et al. 2019; DAgger, Ross et al.
2011) with the closed-loop expert (``b2ff_gym.expert``) as the interventionist.

Per (task, rollout r): reset to a freshly sampled placement (seed ``TAKEOVER_SEED_BASE + r``: disjoint
from ``collect-demos``' placements and from LIBERO's 50 held-out init states), run the policy's joint
mode for up to the suite's horizon, snapshotting every decision point. Then from ``takeovers`` of those
snapshots, drawn uniformly (seeded), a fresh expert finishes the task; each successful continuation is
one demo, in exactly ``collect-demos``' layout (``<out>/<suite>.hdf5``), so ``b2ff train-policy
--extra-demos <out>`` trains on it beside the scripted demos. The env gets ``expert_extra_steps`` past
the usual horizon, so a takeover late in a failed rollout still has time to finish.

Resumable like ``collect-demos``: one shard + JSON sidecar per rollout under ``<out>/shards/<suite>/``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path
from typing import Annotated, Any

import h5py
import numpy as np

from b2ff_gym.demos import record_expert, shard_dir, write_demos, write_h5_atomic
from b2ff_gym.flags import shown_default
from b2ff_gym.jobs import chunk_jobs, run_jobs
from b2ff_gym.suites import get_suite, num_tasks, task_meta
from b2ff_policy.protocol import NominalPolicy
from b2ff_policy.reference.policy import ReferencePolicy, checkpoint_fingerprint, shipped_checkpoint
from b2ff_policy.rollout import EpisodeHooks, run_episode

TAKEOVER_SEED_BASE = 200_000  # rollout r starts from sampled placement seed TAKEOVER_SEED_BASE + r


@dataclasses.dataclass(frozen=True)
class TakeoverConfig:
    """Run the reference policy, let the scripted expert take over from its states, keep the expert's demos."""

    suite: str = "Goal"  # suite whose policy runs
    checkpoint: Path | None = None  # reference-policy dir (None: the shipped one of the suite)
    tasks: Annotated[tuple[int, ...], shown_default("every task")] = ()  # task ids
    rollouts: int = 20  # policy rollouts per task (placements TAKEOVER_SEED_BASE + 0 .. rollouts-1)
    takeovers: int = 2  # expert takeovers per rollout, from distinct decision points drawn uniformly
    # also take over from rollouts the policy solved on its own (off: only failed rollouts, where the
    # policy's states are the ones the scripted demos lack)
    from_successes: bool = False
    noise_std: float = 0.0  # DART noise on the expert's executed arm action (the label stays clean)
    expert_extra_steps: int = 300  # sim steps the expert may run past the suite's usual horizon
    workers: int = 2  # processes, one env each
    seed: int = 0  # seeds the takeover points and the noise
    out: Path = Path("runs/demos_takeover")  # <out>/<suite>.hdf5 and <out>/shards/
    # the simulator's physics: exact (bitwise LIBERO's) | split (~2x faster, not the same bits: README "Physics")
    physics: str = "exact"


def takeover_key(task_id: int, rollout: int, k: int) -> str:
    return f"demo_{task_id:02d}_{rollout:03d}_t{k}"


def _rollout_name(task_id: int, rollout: int) -> str:
    return f"rollout_{task_id:02d}_{rollout:03d}"


class _DecisionSnapshots(EpisodeHooks):
    """The env's snapshot at every decision point; pauses the policy at the suite's usual horizon."""

    def __init__(self, env_u: Any, horizon: int) -> None:
        self.env_u, self.horizon = env_u, horizon
        self.snaps: list[Any] = []

    def pause(self, obs: Any, info: dict[str, Any]) -> bool:
        if info["episode_sim_steps"] >= self.horizon:
            return True
        self.snaps.append((self.env_u.snapshot(), obs, info))
        return False


def run_takeovers(
    env: Any, policy: Any, task_id: int, rollout: int, cfg: TakeoverConfig
) -> tuple[dict[str, Any], list[tuple[str, dict[str, Any], dict[str, Any]]]]:
    """One policy rollout and its expert takeovers: (summary, [(demo key, arrays, attrs), ...])."""
    from b2ff_gym.expert import ScriptedExpert

    env_u = env.unwrapped
    horizon = env_u.suite.max_episode_steps  # the policy gets the usual budget; the env allows more
    pseed = TAKEOVER_SEED_BASE + rollout
    obs, info = env.reset(seed=pseed, options={"task_id": task_id, "placement_seed": pseed})
    policy.reset(info["instruction"], seed=pseed)
    home_pose = ScriptedExpert(env).home_pose  # the reset pose anchors the takeover expert's rotations
    L = policy.chunk_length
    hooks = _DecisionSnapshots(env_u, horizon)
    run = run_episode(env, NominalPolicy(policy), obs, info, hooks=hooks, per_action=True)
    if run.error:
        raise ValueError(run.error)
    snaps, success, info = hooks.snaps, run.success, run.info
    summary: dict[str, Any] = {
        "suite": env_u.suite.name,
        "task_id": task_id,
        "rollout": rollout,
        "placement_seed": pseed,
        "policy_success": success,
        "policy_steps": int(info["episode_sim_steps"]),
        "takeovers": [],
    }
    demos: list[tuple[str, dict[str, Any], dict[str, Any]]] = []
    if success and not cfg.from_successes:
        return summary, demos
    rng = np.random.default_rng([cfg.seed, task_id, rollout])
    points = np.arange(1, len(snaps))  # decision point 0 is the clean start: an ordinary demo
    chosen = sorted(rng.choice(points, size=min(cfg.takeovers, len(points)), replace=False).tolist())
    for k, d in enumerate(chosen):
        snap, _, _ = snaps[d]
        obs, info = env_u.restore(snap)
        ep = record_expert(env, obs, info, noise_std=cfg.noise_std, rng=rng, home_pose=home_pose)
        key = takeover_key(task_id, rollout, k)
        summary["takeovers"].append(
            {
                "key": key,
                "decision_point": int(d),
                "start_step": int(d * L),
                "success": ep["success"],
                "steps": ep["steps"],
            }
        )
        if ep["success"]:
            attrs = {
                "task_id": task_id,
                "init_state_id": rollout,
                "placement_seed": pseed,
                "noise_std": cfg.noise_std,
                "seed": cfg.seed,
                "instruction": ep["instruction"],
                "num_samples": ep["steps"],
                "takeover_step": int(info["episode_sim_steps"]),
                "policy_success": success,
            }
            demos.append((key, ep["arrays"], attrs))
    return summary, demos


def _done(out: Path, suite: str) -> dict[tuple[int, int], dict[str, Any]]:
    d = shard_dir(out, suite)
    res = {}
    if d.exists():
        for p in d.glob("rollout_*.json"):
            s = json.loads(p.read_text())
            res[(s["task_id"], s["rollout"])] = s
    return res


def _job(job: dict[str, Any]) -> list[dict[str, Any]]:
    import torch

    from b2ff_gym.env import B2FFLiberoEnv

    torch.set_num_threads(1)
    cfg = TakeoverConfig(**{**job["cfg"], "out": Path(job["cfg"]["out"])})
    policy = ReferencePolicy.load(job["checkpoint"])
    suite, task = job["suite"], job["task_id"]
    env = B2FFLiberoEnv(suite, obs_mode="state", task_id=task, physics=cfg.physics)
    env.horizon = env.suite.max_episode_steps + cfg.expert_extra_steps  # room for late takeovers
    d = shard_dir(cfg.out, suite)
    d.mkdir(parents=True, exist_ok=True)
    out = []
    for r in job["rollouts"]:
        t0 = time.perf_counter()
        summary, demos = run_takeovers(env, policy, task, r, cfg)
        name = _rollout_name(task, r)
        if demos:
            write_demos(d / f"{name}.hdf5", demos)
        summary["seconds"] = round(time.perf_counter() - t0, 3)
        summary["checkpoint"] = job["checkpoint"]
        summary["checkpoint_sha"] = job["checkpoint_sha"]
        summary["physics"] = cfg.physics
        tmp = d / f"{name}.json.tmp"
        tmp.write_text(json.dumps(summary))
        os.replace(tmp, d / f"{name}.json")  # written last: its presence means the rollout is complete
        out.append(summary)
    env.close()
    return out


def _counts(summaries: list[dict[str, Any]]) -> dict[str, int]:
    demos = sum(t["success"] for s in summaries for t in s["takeovers"])
    return {"policy_failed": sum(not s["policy_success"] for s in summaries), "demos": demos}


def collect_takeovers(cfg: TakeoverConfig) -> Path:
    """Collect (resumably, in parallel) and build ``<out>/<suite>.hdf5``; returns its path."""
    suite = get_suite(cfg.suite).name
    ckpt = str(cfg.checkpoint or shipped_checkpoint(suite))
    sha = checkpoint_fingerprint(ckpt)
    done = _done(cfg.out, suite)
    # same path *and* same weights (a retrained checkpoint at the same path is another policy)
    other = {s["checkpoint"] for s in done.values() if s["checkpoint"] != ckpt or s.get("checkpoint_sha") != sha}
    if other:
        raise ValueError(
            f"{shard_dir(cfg.out, suite)} holds rollouts of another checkpoint ({sorted(other)}): use another --out"
        )
    mixed = sorted({s.get("physics", "exact") for s in done.values()} - {cfg.physics})
    if mixed:
        raise ValueError(
            f"{shard_dir(cfg.out, suite)} holds rollouts made with physics={mixed[0]}, not {cfg.physics!r}: "
            "use another --out"
        )
    meta = json.loads((Path(ckpt) / "config.json").read_text())
    if meta.get("suite") not in (None, suite):
        raise ValueError(f"checkpoint {ckpt} is for suite {meta.get('suite')!r}, not {suite!r}")
    tasks = list(cfg.tasks) or list(range(num_tasks(suite)))
    for t in tasks:
        task_meta(suite, t)  # validates
    if cfg.rollouts < 1 or cfg.takeovers < 1:
        raise ValueError("rollouts and takeovers must be >= 1")
    plain = {**dataclasses.asdict(cfg), "out": str(cfg.out), "checkpoint": ckpt}
    jobs = []
    for t in tasks:
        todo = [r for r in range(cfg.rollouts) if (t, r) not in done]
        for rollouts in chunk_jobs(todo, cfg.workers, 5):
            jobs.append(
                {
                    "cfg": plain,
                    "checkpoint": ckpt,
                    "checkpoint_sha": sha,
                    "suite": suite,
                    "task_id": t,
                    "rollouts": rollouts,
                }
            )
    total = sum(len(j["rollouts"]) for j in jobs)
    t_start = time.perf_counter()
    run_jobs(None, _job, jobs, total, workers=cfg.workers, desc=f"takeovers {suite}", unit="rollout", counts=_counts)
    path = build_takeover_file(cfg, suite, tasks, ckpt, sha)
    print(f"{path}: built in {time.perf_counter() - t_start:.1f} s")
    return path


def build_takeover_file(cfg: TakeoverConfig, suite: str, tasks: list[int], ckpt: str, sha: str = "") -> Path:
    """Merge the rollouts' demo shards of ``tasks`` into ``<out>/<suite>.hdf5`` (collect-demos' layout)."""
    done = _done(cfg.out, suite)
    d = shard_dir(cfg.out, suite)
    stats: dict[str, dict[str, int]] = {}
    mine = sorted((k, s) for k, s in done.items() if k[0] in tasks and k[1] < cfg.rollouts)
    for (t, _), s in mine:
        st = stats.setdefault(str(t), {"rollouts": 0, "policy_failed": 0, "takeovers": 0, "demos": 0})
        st["rollouts"] += 1
        st["policy_failed"] += not s["policy_success"]
        st["takeovers"] += len(s["takeovers"])
        st["demos"] += sum(x["success"] for x in s["takeovers"])
    path = cfg.out / f"{suite}.hdf5"

    def fill(f: Any) -> None:
        data = f.create_group("data")
        total = n = 0
        for (t, r), s in mine:
            if not any(x["success"] for x in s["takeovers"]):
                continue
            with h5py.File(d / f"{_rollout_name(t, r)}.hdf5", "r") as src:
                for key in src:
                    src.copy(src[key], data, name=key)
                    total += int(src[key].attrs["num_samples"])
                    n += 1
        data.attrs["suite"] = get_suite(suite).name
        data.attrs["libero_name"] = get_suite(suite).libero_name
        data.attrs["env_args"] = json.dumps({"suite": suite, "obs_mode": "state", "action_chunk": None})
        data.attrs["placements"] = "takeover"
        data.attrs["checkpoint"] = ckpt
        data.attrs["checkpoint_sha"] = sha
        data.attrs["total"] = total
        data.attrs["n_demos"] = n
        data.attrs["per_task"] = json.dumps(stats)

    write_h5_atomic(path, fill)
    return path
