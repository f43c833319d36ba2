"""Scripted demonstrations: ``b2ff collect-demos`` and ``b2ff render-demos`` (paper App. E).

Layout (robomimic / LIBERO-like), one file per suite, ``<out>/<suite>.hdf5``::

    data/                      attrs: suite, libero_name, env_args (JSON), total, n_attempts, n_failed
      demo_<task>_<init>_<k>/  attrs: task_id, init_state_id, instruction, noise_std, seed, num_samples
        actions         (T, 7) float32   the expert's clean action (the label; DART-style)
        executed_actions(T, 7) float32   what was executed (actions + noise, clipped)
        states          (T, D) float64   flattened MuJoCo state [time, qpos, qvel] before each action
        obs/state       (T, 16) float32  env "state" observation before each action
        obs/object_state(T, S) float32   env "object_state" observation before each action
        rewards, dones  (T,)

No images: ``render-demos`` replays ``states`` into chosen cameras / sizes (rendering costs ~10x the
physics here). Crash safety: each episode is first written to its own shard file by an atomic
rename; the suite file is rebuilt from the shards into a temporary file and renamed over the old
one. Killing the job at any point leaves readable files, and a rerun skips the shards it has.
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
from tqdm import tqdm

from b2ff_gym.flags import shown_default
from b2ff_gym.jobs import JobPool, chunk_jobs, run_jobs, worker_env
from b2ff_gym.physics import PHYSICS
from b2ff_gym.suites import get_suite, num_tasks, task_meta


@dataclasses.dataclass(frozen=True)
class CollectConfig:
    """Collect successful scripted-expert demonstrations into one HDF5 file per suite."""

    suites: tuple[str, ...] = ("Object", "Spatial", "Goal", "Long")  # suites to collect
    tasks: Annotated[tuple[int, ...], shown_default("every task")] = ()  # task ids
    n_demos: int = 50  # successful demos per task (one per init state where possible)
    noise_levels: tuple[float, ...] = (0.0,)  # DART: Gaussian std on the executed arm action, cycled over demos
    refill_noise: float = 0.05  # std of the extra passes that refill init states whose clean attempt failed
    max_passes: int = 3  # passes over the init states before a task gives up
    workers: int = 2  # processes, one env each
    seed: int = 0  # base seed of the noise
    # <out>/<suite>.hdf5 and <out>/shards/; the default is where train-policy, train-selector and dagger read
    out: Path = Path("runs/demos_sampled")
    # "sampled": fresh placements from LIBERO's own samplers (placement seed = PLACEMENT_SEED_BASE + slot),
    # so LIBERO's 50 standard init states (the evaluation ones) stay held out; "init-states": those 50
    placements: str = "sampled"
    # the simulator's physics: exact (bitwise LIBERO's) | split (~2x faster, not the same bits: README
    # "Physics"); the demo file records it
    physics: str = "exact"


@dataclasses.dataclass(frozen=True)
class RenderConfig:
    """Re-render collected demos' states into images: <out>/<suite>_<H>px.hdf5."""

    suites: tuple[str, ...] = ("Goal",)  # suites whose demo file is rendered
    cameras: tuple[str, ...] = ("agentview", "robot0_eye_in_hand")  # MuJoCo camera names
    height: int = 128  # image height (px)
    width: int = 128  # image width (px)
    every: int = 1  # render every k-th step (e.g. 10 = decision points of L=10 chunks)
    max_demos: int | None = None  # cap per suite (None: all)
    out: Path = Path("runs/demos_sampled")  # where <suite>.hdf5 is read and the image file written


# ---------------------------------------------------------------------- one episode
PLACEMENTS = ("init-states", "sampled")
PLACEMENT_SEED_BASE = 100_000  # sampled placement slot i uses seed PLACEMENT_SEED_BASE + i


def demo_key(task_id: int, init_state_id: int, attempt: int) -> str:
    return f"demo_{task_id:02d}_{init_state_id:02d}_{attempt}"


def collect_episode(
    env: Any, task_id: int, init_state_id: int, *, noise_std: float, seed: int, placement_seed: int | None = None
) -> dict[str, Any]:
    """Run the expert once; returns arrays (see module doc) and ``success``. With ``placement_seed`` the
    episode starts from a freshly sampled placement instead of init state ``init_state_id``.

    With ``noise_std > 0`` the executed arm action is the expert's plus N(0, std^2) (gripper untouched)
    and the label is the expert's clean action (DART, Laskey et al. 2017).
    """
    start = {"init_state_id": init_state_id} if placement_seed is None else {"placement_seed": placement_seed}
    obs, info = env.reset(seed=seed, options={"task_id": task_id, **start})
    return record_expert(env, obs, info, noise_std=noise_std, rng=np.random.default_rng(seed))


def record_expert(
    env: Any,
    obs: dict[str, Any],
    info: dict[str, Any],
    *,
    noise_std: float,
    rng: np.random.Generator,
    home_pose: tuple[Any, Any] | None = None,
) -> dict[str, Any]:
    """Let a fresh expert finish the episode from the env's current state (a reset, or a restored
    mid-episode snapshot: expert takeover, with the episode's reset ``home_pose``, see ``ScriptedExpert``);
    record every step as in ``collect_episode``."""
    from b2ff_gym.expert import ScriptedExpert

    raw = env.unwrapped.raw_env
    expert = ScriptedExpert(env, home_pose=home_pose)
    rec: dict[str, list[Any]] = {k: [] for k in ("actions", "executed_actions", "states", "state", "object_state")}
    rec["rewards"], rec["dones"] = [], []
    term = trunc = False
    while not (term or trunc):
        rec["states"].append(raw.env.sim.get_state().flatten())
        rec["state"].append(obs["state"])
        rec["object_state"].append(obs["object_state"])
        a = expert.act(obs)  # float32: what is stored is exactly what runs, so states replay bitwise
        executed = a.copy()
        if noise_std > 0:
            executed[:6] = np.clip(a[:6] + rng.normal(0.0, noise_std, 6), -1.0, 1.0).astype(np.float32)
        obs, r, term, trunc, info = env.step(executed)
        rec["actions"].append(a)
        rec["executed_actions"].append(executed)
        rec["rewards"].append(r)
        rec["dones"].append(term)
    out = {
        "actions": np.asarray(rec["actions"], np.float32).reshape(-1, 7),
        "executed_actions": np.asarray(rec["executed_actions"], np.float32).reshape(-1, 7),
        "states": np.asarray(rec["states"], np.float64),
        "obs/state": np.asarray(rec["state"], np.float32),
        "obs/object_state": np.asarray(rec["object_state"], np.float32),
        "rewards": np.asarray(rec["rewards"], np.float32),
        "dones": np.asarray(rec["dones"], np.bool_),
    }
    return {"arrays": out, "success": bool(term), "steps": len(rec["actions"]), "instruction": info["instruction"]}


def write_demos(path: Path, demos: list[tuple[str, dict[str, Any], dict[str, Any]]]) -> None:
    """Demo groups ``(key, datasets, attributes)`` as one shard file, written atomically."""

    def fill(f: Any) -> None:
        for key, arrays, attrs in demos:
            g = f.create_group(key)
            for k, v in arrays.items():
                g.create_dataset(k, data=v)
            for k, v in attrs.items():
                g.attrs[k] = v

    write_h5_atomic(path, fill)


def write_h5_atomic(path: Path, fill: Any) -> None:

    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    with h5py.File(tmp, "w") as f:
        fill(f)
    os.replace(tmp, path)  # atomic: a reader sees the old file or the complete new one


# ---------------------------------------------------------------------- workers
def shard_dir(out: Path, suite: str) -> Path:
    return out / "shards" / suite


def _done_shards(out: Path, suite: str) -> dict[tuple[int, int, int], dict[str, Any]]:
    """Finished attempts of a suite: (task, init, attempt) -> summary (from the shard's JSON sidecar)."""
    d = shard_dir(out, suite)
    res = {}
    if d.exists():
        for p in d.glob("*.json"):
            s = json.loads(p.read_text())
            res[(s["task_id"], s["init_state_id"], s["attempt"])] = s
    return res


def _worker_env(suite: str, task: int, physics: str = "exact") -> Any:
    """The worker's env for (suite, task), kept by the next job of the same task (``jobs.worker_env``)."""
    from b2ff_gym.env import B2FFLiberoEnv

    def make() -> Any:
        return B2FFLiberoEnv(suite, obs_mode="state", task_id=task, physics=physics)

    return worker_env(("demos", suite, task, physics), make)


def _collect_job(job: dict[str, Any]) -> list[dict[str, Any]]:
    suite, task, out = job["suite"], job["task_id"], Path(job["out"])
    physics = job.get("physics", "exact")
    env = _worker_env(suite, task, physics)
    d = shard_dir(out, suite)
    d.mkdir(parents=True, exist_ok=True)
    summaries = []
    sampled = job.get("placements", "init-states") == "sampled"
    for init_id, attempt, noise, seed in job["attempts"]:
        t0 = time.perf_counter()
        pseed = PLACEMENT_SEED_BASE + init_id if sampled else None
        try:
            ep = collect_episode(env, task, init_id, noise_std=noise, seed=seed, placement_seed=pseed)
        except (ValueError, AssertionError) as err:  # the expert gave up (e.g. no free spot): a failed attempt
            ep = {"success": False, "steps": 0, "instruction": task_meta(suite, task)["instruction"], "error": str(err)}
        key = demo_key(task, init_id, attempt)
        summary = {
            "suite": suite,
            "task_id": task,
            "init_state_id": init_id,
            "attempt": attempt,
            "physics": physics,
            "noise_std": noise,
            "seed": seed,
            "placement_seed": pseed,  # None: init_state_id is one of LIBERO's standard init states
            "success": ep["success"],
            "error": ep.get("error"),
            "steps": ep["steps"],
            "seconds": round(time.perf_counter() - t0, 3),
            "instruction": ep["instruction"],
        }
        if ep["success"]:
            attrs = {k: summary[k] for k in ("task_id", "init_state_id", "noise_std", "seed", "instruction")}
            ps = summary["placement_seed"]
            attrs.update(placement_seed=-1 if ps is None else ps, num_samples=ep["steps"])
            write_demos(d / f"{key}.hdf5", [(key, ep["arrays"], attrs)])
        # the sidecar is written last: its presence means the attempt is complete
        tmp = d / f"{key}.json.tmp"
        tmp.write_text(json.dumps(summary))
        os.replace(tmp, d / f"{key}.json")
        summaries.append(summary)
    return summaries


def _plan_attempts(
    cfg: CollectConfig, suite: str, task: int, done: dict[tuple[int, int, int], dict[str, Any]]
) -> list[tuple[int, int, float, int]]:
    """The next round of attempts ``(init_state_id, pass, noise_std, seed)`` for one task.

    Pass 0 visits the init states in order (noise cycled over ``noise_levels``); a later pass
    revisits init states without a demo first, with at least ``refill_noise``. A round asks for as
    many attempts as demos are missing, from the lowest pass with unvisited init states. The plan is
    a function of the finished attempts only, so a resumed collection ends with the same demos.
    """
    if cfg.placements not in PLACEMENTS:
        raise ValueError(f"placements {cfg.placements!r} is not one of {', '.join(PLACEMENTS)}")
    if cfg.physics not in PHYSICS:
        raise ValueError(f"physics {cfg.physics!r} is not one of {', '.join(PHYSICS)}")
    # sampled placements: a pool of twice the demos wanted (failed slots are replaced by new ones)
    n_init = task_meta(suite, task)["n_init_states"] if cfg.placements == "init-states" else 2 * cfg.n_demos
    mine = {(i, p): s for (t, i, p), s in done.items() if t == task}
    need = cfg.n_demos - sum(s["success"] for s in mine.values())
    if need <= 0:
        return []
    have = {i for (i, _), s in mine.items() if s["success"]}
    for p in range(cfg.max_passes):
        order = list(range(n_init))
        if p > 0:
            order = [i for i in order if i not in have] + [i for i in order if i in have]
        pending = [i for i in order if (i, p) not in mine]
        if not pending:
            continue
        res = []
        for i in pending[:need]:
            noise = cfg.noise_levels[i % len(cfg.noise_levels)]
            if p > 0:
                noise = max(noise, cfg.refill_noise)
            res.append((i, p, float(noise), cfg.seed + 1000 * p + i))
        return res
    return []


def _round_jobs(cfg: CollectConfig, suite: str, tasks: list[int]) -> list[dict[str, Any]]:
    """The next round's jobs (chunks of attempts of one task), planned from the finished attempts;
    empty when every task has ``n_demos`` or used its passes."""
    done = _done_shards(cfg.out, suite)
    other = sorted({v.get("physics", "exact") for v in done.values()} - {cfg.physics})
    if other:
        raise ValueError(
            f"{shard_dir(cfg.out, suite)} holds demos made with physics={other[0]}, not {cfg.physics!r}: "
            "collect into another --out"
        )
    standard = cfg.placements == "init-states"
    if any((v.get("placement_seed") is None) != standard for v in done.values()):
        raise ValueError(
            f"{shard_dir(cfg.out, suite)} holds demos of the other placement mode than {cfg.placements!r}: "
            "collect into another --out"
        )
    jobs = []
    for t in tasks:
        todo = _plan_attempts(cfg, suite, t, done)
        for attempts in chunk_jobs(todo, cfg.workers, 10):
            jobs.append(
                {
                    "suite": suite,
                    "task_id": t,
                    "out": str(cfg.out),
                    "attempts": attempts,
                    "placements": cfg.placements,
                    "physics": cfg.physics,
                }
            )
    return jobs


def _outcomes(summaries: list[dict[str, Any]]) -> dict[str, int]:
    return {"ok": sum(x["success"] for x in summaries), "failed": sum(not x["success"] for x in summaries)}


def collect_demos(cfg: CollectConfig) -> list[Path]:
    """Collect (resumably, in parallel) and build ``<out>/<suite>.hdf5`` per suite."""
    cfg.out.mkdir(parents=True, exist_ok=True)
    written = []
    for s in cfg.suites:
        suite = get_suite(s).name
        tasks = list(cfg.tasks) or list(range(num_tasks(suite)))
        for t in tasks:
            task_meta(suite, t)  # validates
        t_start = time.perf_counter()
        with JobPool(cfg.workers) as pool:  # spawned on the first round with work, kept for the later ones
            while jobs := _round_jobs(cfg, suite, tasks):  # one round per pass, until no task needs more
                total = sum(len(j["attempts"]) for j in jobs)
                run_jobs(None, _collect_job, jobs, total, pool=pool, desc=f"collect {suite}", counts=_outcomes)
        path = build_suite_file(cfg, suite, tasks)
        print(f"{path}: built in {time.perf_counter() - t_start:.1f} s")
        written.append(path)
    return written


def build_suite_file(cfg: CollectConfig, suite: str, tasks: list[int]) -> Path:
    """Merge the suite's successful shards (at most ``n_demos`` per task of ``tasks``) into
    ``<out>/<suite>.hdf5``. Other tasks with shards in the directory stay in the file with all their demos:
    recollecting one task into a full directory updates that task and keeps the others."""
    done = _done_shards(cfg.out, suite)
    d = shard_dir(cfg.out, suite)
    keep: list[dict[str, Any]] = []
    stats = {}
    for t in sorted(set(tasks) | {task for (task, _, _) in done}):
        mine = sorted(
            (s for (tt, _, _), s in done.items() if tt == t), key=lambda s: (s["attempt"], s["init_state_id"])
        )
        succ = [s for s in mine if s["success"]][: cfg.n_demos if t in tasks else None]
        keep += succ
        stats[str(t)] = {
            "demos": len(succ),
            "attempts": len(mine),
            "failed": sum(not s["success"] for s in mine),
            "init_states_covered": len({s["init_state_id"] for s in succ}),
        }
    path = cfg.out / f"{suite}.hdf5"

    def fill(f: Any) -> None:
        data = f.create_group("data")
        total = 0
        for s in keep:
            key = demo_key(s["task_id"], s["init_state_id"], s["attempt"])
            with h5py.File(d / f"{key}.hdf5", "r") as src:
                src.copy(src[key], data, name=key)
            total += s["steps"]
        data.attrs["suite"] = get_suite(suite).name
        data.attrs["libero_name"] = get_suite(suite).libero_name
        data.attrs["env_args"] = json.dumps({"suite": suite, "obs_mode": "state", "action_chunk": None})
        data.attrs["placements"] = cfg.placements
        if cfg.physics != "exact":  # absent: exact (files made before the option are unchanged)
            data.attrs["physics"] = cfg.physics
        data.attrs["total"] = total
        data.attrs["n_demos"] = len(keep)
        data.attrs["per_task"] = json.dumps(stats)
        data.attrs["n_attempts"] = sum(v["attempts"] for v in stats.values())
        data.attrs["n_failed"] = sum(v["failed"] for v in stats.values())

    write_h5_atomic(path, fill)
    return path


# ---------------------------------------------------------------------- loading / rendering
def load_demos(path: str | Path) -> dict[str, dict[str, Any]]:
    """All demos of a suite file as ``{key: {"attrs": ..., dataset name: array}}`` (small files only)."""
    res: dict[str, dict[str, Any]] = {}
    with h5py.File(path, "r") as f:
        for key, g in f["data"].items():
            item: dict[str, Any] = {"attrs": dict(g.attrs)}
            g.visititems(
                lambda name, obj, item=item: item.__setitem__(name, obj[()]) if hasattr(obj, "shape") else None
            )
            res[key] = item
    return res


def render_demos(cfg: RenderConfig) -> list[Path]:
    """Replay each demo's states (kinematics only: ``mj_forward``) and render the chosen cameras."""
    from b2ff_gym.env import B2FFLiberoEnv
    from b2ff_gym.render import render_camera

    written = []
    for s in cfg.suites:
        suite = get_suite(s).name
        src_path = cfg.out / f"{suite}.hdf5"
        if not src_path.exists():
            raise FileNotFoundError(f"{src_path} not found: run `b2ff collect-demos --suites {s}` first")
        dst = cfg.out / f"{suite}_{cfg.height}px.hdf5"
        env: B2FFLiberoEnv | None = None
        with h5py.File(src_path, "r") as src:
            keys = sorted(src["data"].keys())[: cfg.max_demos]

            def fill(f: Any, keys: list[str] = keys, src: Any = src, suite: str = suite) -> None:
                nonlocal env
                data = f.create_group("data")
                data.attrs["cameras"] = json.dumps(list(cfg.cameras))
                data.attrs["every"] = cfg.every
                by_task: dict[int, list[str]] = {}
                for k in keys:
                    by_task.setdefault(int(src["data"][k].attrs["task_id"]), []).append(k)
                for task, ks in tqdm(sorted(by_task.items()), desc=f"render {suite}", unit="task"):
                    if env is not None:
                        env.close()
                    env = B2FFLiberoEnv(
                        suite, obs_mode="rgb", task_id=task, camera_height=cfg.height, camera_width=cfg.width
                    )
                    env.reset(seed=0, options={"init_state_id": 0})
                    sim = env.raw_env.env.sim
                    for k in ks:
                        states = src["data"][k]["states"][()]
                        idx = np.arange(0, len(states), cfg.every)
                        g = data.create_group(k)
                        g.create_dataset("step_index", data=idx)
                        frames: dict[str, list[np.ndarray]] = {c: [] for c in cfg.cameras}
                        for t in idx:
                            sim.set_state_from_flattened(states[t])
                            sim.forward()
                            for c in cfg.cameras:
                                frames[c].append(render_camera(env, c))
                        for c in cfg.cameras:
                            g.create_dataset(f"obs/{c}_image", data=np.asarray(frames[c]), compression="gzip")

            write_h5_atomic(dst, fill)
        if env is not None:
            env.close()
        print(f"wrote {dst}")
        written.append(dst)
    return written
