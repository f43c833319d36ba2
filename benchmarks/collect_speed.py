"""Demo-collection speed of ``b2ff collect-demos``.

    python benchmarks/collect_speed.py [--publish]

1. Sim steps/s of one collection worker (expert + recording, ``collect_episode``) against the raw
   LIBERO env replaying the same executed actions (target >= 0.85x).
2. 1 -> 2 workers: wall time of ``collect_demos`` for the same demos (target >= 1.8x).
3. An estimate of 50 demos x 40 tasks from (2) and the per-episode times of
   ``runs/bench/expert_success.jsonl`` if it exists.
Writes ``runs/bench/collect_speed.json``; with ``--publish`` appends a table, with the command and date, to
``benchmarks/results/collect_speed.md``.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import tyro
from _publish import publish  # benchmarks/_publish.py


@dataclasses.dataclass(frozen=True)
class Args:
    suite: str = "Spatial"
    task_id: int = 0
    episodes: int = 6  # episodes for the per-worker measurement
    scaling_demos: int = 8  # demos per run of the 1 vs 2 worker comparison
    out: Path = Path("runs/bench/collect_speed.json")
    publish: bool = False  # append a table to benchmarks/results/collect_speed.md


def main(args: Args) -> None:
    from b2ff_gym import _libero
    from b2ff_gym.demos import CollectConfig, collect_demos, collect_episode
    from b2ff_gym.env import B2FFLiberoEnv
    from b2ff_gym.suites import NUM_SETTLE_STEPS, SETTLE_ACTION, get_suite

    res: dict = {"suite": args.suite, "task_id": args.task_id}
    env = B2FFLiberoEnv(args.suite, obs_mode="state", task_id=args.task_id)
    collect_episode(env, args.task_id, 0, noise_std=0.0, seed=0)  # warm-up
    steps, wall, replays = 0, 0.0, []
    for i in range(args.episodes):
        t0 = time.perf_counter()
        ep = collect_episode(env, args.task_id, i, noise_std=0.0, seed=i)
        wall += time.perf_counter() - t0
        steps += ep["steps"] + NUM_SETTLE_STEPS
        replays.append((i, ep["arrays"]["executed_actions"]))
    env.close()
    res["collect_steps_per_s"] = steps / wall
    # raw LIBERO: reset to the same init state, replay the executed actions, nothing else
    info = _libero.task_info(get_suite(args.suite).libero_name, args.task_id)
    raw = _libero.make_raw_env(info["bddl_file"], render=False, fast_step=False)  # LIBERO's own step
    raw.seed(0)
    raw.reset()
    inits = _libero.init_states(get_suite(args.suite).libero_name, args.task_id)
    steps, wall = 0, 0.0
    for i, acts in replays:
        t0 = time.perf_counter()
        raw.reset()
        raw.set_init_state(inits[i])
        for _ in range(NUM_SETTLE_STEPS):
            raw.step(np.asarray(SETTLE_ACTION))
        for a in acts:
            raw.step(a)
        wall += time.perf_counter() - t0
        steps += len(acts) + NUM_SETTLE_STEPS
    raw.close()
    res["raw_steps_per_s"] = steps / wall
    res["collect_vs_raw"] = res["collect_steps_per_s"] / res["raw_steps_per_s"]
    print(
        f"per worker: collect {res['collect_steps_per_s']:.1f} steps/s, raw {res['raw_steps_per_s']:.1f} "
        f"steps/s -> {res['collect_vs_raw']:.2f}x (target >= 0.85x)"
    )

    times = {}
    for w in (1, 2):
        out = Path(f"runs/bench/collect_speed_w{w}")
        shutil.rmtree(out, ignore_errors=True)
        cfg = CollectConfig(suites=(args.suite,), tasks=(args.task_id,), n_demos=args.scaling_demos, workers=w, out=out)
        t0 = time.perf_counter()
        collect_demos(cfg)
        times[w] = time.perf_counter() - t0
    res["wall_s_1_worker"], res["wall_s_2_workers"] = times[1], times[2]
    res["scaling_1_to_2"] = times[1] / times[2]
    print(
        f"{args.scaling_demos} demos: 1 worker {times[1]:.1f} s, 2 workers {times[2]:.1f} s -> "
        f"{res['scaling_1_to_2']:.2f}x (target >= 1.8x)"
    )

    sweep = Path("runs/bench/expert_success.jsonl")
    if sweep.exists():
        rows = [json.loads(x) for x in sweep.read_text().splitlines() if x.strip()]
        per_task: dict = {}
        for r in rows:
            per_task.setdefault((r["suite"], r["task_id"]), []).append(r)
        # 50 demos per task: successes needed / success rate attempts, each at the task's mean time
        worker_s = 0.0  # one worker's seconds: 50 successes need 50 / success-rate attempts (capped)
        for rs in per_task.values():
            sr = max(float(np.mean([r["success"] for r in rs])), 0.02)
            worker_s += min(50 / sr, 150) * float(np.mean([r["seconds"] for r in rs]))
        res["estimate_50x40_wall_s_2_workers"] = worker_s / res["scaling_1_to_2"]
        res["estimate_from"] = f"{len(rows)} episodes of {sweep} ({len(per_task)} tasks)"
        print(
            f"estimate 50 demos x {len(per_task)} tasks on 2 workers: "
            f"{res['estimate_50x40_wall_s_2_workers'] / 60:.0f} min"
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=1) + "\n")
    if args.publish:
        lines = [f"- {args.suite} task {args.task_id}", "", "| measure | value |", "|---|---|"]
        lines += [f"| {k} | {v:.3f} |" if isinstance(v, float) else f"| {k} | {v} |" for k, v in res.items()]
        path = publish("collect_speed", "\n".join(lines), sys.argv)
        print(f"appended to {path}")


if __name__ == "__main__":
    main(tyro.cli(Args))
