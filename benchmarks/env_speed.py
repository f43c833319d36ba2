"""Raw LIBERO vs B2FFLiberoEnv with the same actions: step, reset and chunked-rgb throughput.

    .venv/bin/python benchmarks/env_speed.py [--steps 300] [--out runs/bench/env_speed.json]

Rows:
  state step     raw ControlEnv (no renderer)          vs our obs_mode="state", single steps
  overhead       time inside raw LIBERO's step vs our whole step, on the same trajectory
  rgb step       raw OffScreenRenderEnv (2 cameras)    vs our obs_mode="rgb+state", single steps
  rgb chunk L=10 -                                     vs our obs_mode="rgb+state", action_chunk=10
  reset          raw hard reset + set_init_state       vs our reset (init state + 10 settle steps)
Targets (issue 2): state overhead <= 5 %, reset <= 0.5 s, chunked rgb >= 5x per-step rgb.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

import b2ff_gym
from b2ff_gym import _libero

SUITE, TASK = "libero_goal", 1


def _actions(n: int) -> np.ndarray:
    a = np.random.default_rng(0).normal(0, 0.3, (n, 7))
    a[:, 3:6] = 0
    return np.clip(a, -1, 1)


def _time_raw_steps(render: bool, actions: np.ndarray) -> float:
    from libero.libero.envs.env_wrapper import ControlEnv, OffScreenRenderEnv

    bddl = _libero.task_info(SUITE, TASK)["bddl_file"]
    cls = OffScreenRenderEnv if render else ControlEnv
    kw = {} if render else {"use_camera_obs": False, "has_offscreen_renderer": False}
    env = cls(bddl_file_name=bddl, camera_heights=128, camera_widths=128, **kw)
    env.reset()
    env.set_init_state(_libero.init_states(SUITE, TASK)[0])
    for a in actions[:5]:
        env.step(a)
    t = time.perf_counter()
    for a in actions:
        env.step(a)
    dt = (time.perf_counter() - t) / len(actions)
    # the raw hard reset LIBERO does by default, + init state
    t = time.perf_counter()
    for i in range(3):
        env.reset()
        env.set_init_state(_libero.init_states(SUITE, TASK)[i])
    reset_s = (time.perf_counter() - t) / 3
    env.close()
    return dt, reset_s


def _time_ours(obs_mode: str, chunk: int | None, actions: np.ndarray) -> tuple[float, float, float]:
    """(s per sim step, s per reset, s per sim step spent inside raw LIBERO's step) on one trajectory."""
    env = gym.make("B2FFLibero-Goal-v0", obs_mode=obs_mode, action_chunk=chunk, horizon=10_000)
    env.reset(seed=0, options={"task_id": TASK, "init_state_id": 0})
    raw = env.unwrapped.raw_env
    inner = [0.0]
    raw_step = raw.step

    def timed_step(a):
        t0 = time.perf_counter()
        out = raw_step(a)
        inner[0] += time.perf_counter() - t0
        return out

    raw.step = timed_step  # same trajectory, so the overhead is ours alone
    L = chunk or 1
    batches = actions.reshape(-1, L, 7) if chunk else actions
    for b in batches[:2]:
        env.step(b)
    inner[0] = 0.0
    t = time.perf_counter()
    for b in batches:
        env.step(b)
    dt = (time.perf_counter() - t) / len(actions)  # per sim step
    inner_dt = inner[0] / len(actions)
    t = time.perf_counter()
    for i in range(10):
        env.reset(options={"task_id": TASK, "init_state_id": i})
    reset_s = (time.perf_counter() - t) / 10
    env.close()
    return dt, reset_s, inner_dt


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--out", type=Path, default=Path("runs/bench/env_speed.json"))
    args = p.parse_args()
    n = args.steps - args.steps % 10
    acts = _actions(n)
    raw_state, raw_reset = _time_raw_steps(False, acts)
    raw_rgb, _ = _time_raw_steps(True, acts[: max(n // 3, 30)])
    our_state, our_reset, our_state_inner = _time_ours("state", None, acts)
    our_rgb, _, _ = _time_ours("rgb+state", None, acts[: max(n // 3, 30)])
    our_chunk, _, _ = _time_ours("rgb+state", 10, acts)
    rows = [
        ("state step (steps/s)", 1 / raw_state, 1 / our_state, "separate envs: trajectories differ"),
        (
            "state step wrapper overhead",
            1 / our_state_inner,
            1 / our_state,
            f"{100 * (our_state / our_state_inner - 1):+.2f} % over raw step, same trajectory",
        ),
        ("rgb step (steps/s)", 1 / raw_rgb, 1 / our_rgb, "raw renders via observables, 2 x 128 px"),
        ("rgb chunk L=10 (steps/s)", float("nan"), 1 / our_chunk, f"{our_rgb / our_chunk:.1f}x our per-step rgb"),
        ("reset + init state (s)", raw_reset, our_reset, f"{raw_reset / our_reset:.1f}x faster (raw = hard reset)"),
    ]
    import mujoco

    gl = os.environ.get("MUJOCO_GL")
    print(f"mujoco {mujoco.__version__}, numpy {np.__version__}, MUJOCO_GL={gl}, {SUITE} task {TASK}")
    print(f"| {'measure':<28} | {'raw LIBERO':>10} | {'b2ff_gym':>10} | note")
    print(f"|{'-' * 30}|{'-' * 12}|{'-' * 12}|------")
    for name, raw, ours, note in rows:
        print(f"| {name:<28} | {raw:>10.3f} | {ours:>10.3f} | {note}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        json.dumps(
            {
                "mujoco": mujoco.__version__,
                "b2ff_gym": b2ff_gym.__version__,
                "rows": [{"measure": r[0], "raw": r[1], "b2ff_gym": r[2], "note": r[3]} for r in rows],
            },
            indent=2,
        )
    )
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
