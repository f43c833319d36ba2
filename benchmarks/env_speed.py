"""Simulation speed: raw LIBERO, ``B2FFLiberoEnv`` on LIBERO's step, and on the fast step (exact and split).

    .venv/bin/python benchmarks/env_speed.py [--steps 300] [--suite Goal --task 1] [--out runs/bench/env_speed.json]

All rows run in one process, one after the other, on the same actions (seeded Gaussian, random gripper):

  state step   raw LIBERO ControlEnv (its own step, no renderer) | B2FFLiberoEnv(fast_step=False) | fast
               (physics="exact", bitwise LIBERO's) | fast with physics="split"
  physics      pure ``mj_step`` x substeps, from the states the fast run visited (same scene, same trajectory):
               the ratio step time / physics is how close a step is to its physics
  rgb step     per-step rgb+state (2 cameras, 128 px): LIBERO's step vs fast
  rgb chunk    rgb+state with action_chunk=10 (renders once per chunk): LIBERO's step vs fast
  reset        B2FFLiberoEnv reset (cached model, init state, 10 settle steps): LIBERO's step vs fast

Writes ``--out`` (JSON) and appends a dated section to ``benchmarks/results/env_speed.md``.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
import time
from pathlib import Path

import mujoco
import numpy as np

import b2ff_gym
from b2ff_gym import _libero
from b2ff_gym.env import B2FFLiberoEnv
from b2ff_gym.suites import get_suite

_STATE = mujoco.mjtState.mjSTATE_INTEGRATION


def _actions(n: int, chunk: int | None = None) -> np.ndarray:
    rng = np.random.default_rng(0)
    a = np.clip(rng.normal(0.0, 0.4, (n, 7)), -1.0, 1.0)
    a[:, 6] = np.where(rng.random(n) < 0.5, -1.0, 1.0)
    return a if chunk is None else a.reshape(-1, chunk, 7)


def _time_raw(libero_name: str, task: int, actions: np.ndarray) -> float:
    """s per control step of LIBERO's own ControlEnv (state only), after 5 warm-up steps."""
    raw = _libero.make_raw_env(_libero.task_info(libero_name, task)["bddl_file"], render=False, fast_step=False)
    raw.seed(0)
    raw.reset()
    raw.set_init_state(_libero.init_states(libero_name, task)[0])
    for a in actions[:5]:
        raw.step(a)
    t = time.perf_counter()
    for a in actions:
        raw.step(a)
    dt = (time.perf_counter() - t) / len(actions)
    raw.close()
    return dt


def _time_env(
    suite: str,
    task: int,
    actions: np.ndarray,
    *,
    fast: bool,
    obs_mode: str,
    chunk: int | None,
    record: bool = False,
    physics: str = "exact",
) -> dict:
    """s per sim step of B2FFLiberoEnv, s per reset, and (``record``) the MuJoCo state before each step."""
    env = B2FFLiberoEnv(suite, obs_mode=obs_mode, action_chunk=chunk, horizon=100_000, fast_step=fast, physics=physics)
    env.reset(seed=0, options={"task_id": task, "init_state_id": 0})
    model, data = env.raw_env.env.sim.model._model, env.raw_env.env.sim.data._data
    for b in actions[:2]:
        env.step(b)
    states = []
    t = time.perf_counter()
    for b in actions:
        if record:
            t_rec = time.perf_counter()
            s = np.empty(mujoco.mj_stateSize(model, _STATE))
            mujoco.mj_getState(model, data, s, _STATE)
            states.append(s)
            t += time.perf_counter() - t_rec  # recording is not the step's cost
        env.step(b)
    steps = len(actions) * (chunk or 1)
    dt = (time.perf_counter() - t) / steps
    t = time.perf_counter()
    for i in range(10):
        env.reset(options={"task_id": task, "init_state_id": i})
    reset_s = (time.perf_counter() - t) / 10
    out = {"step_s": dt, "reset_s": reset_s}
    out["n_substeps"] = int(env.raw_env.env.control_timestep / env.raw_env.env.model_timestep)
    if record:  # pure physics from the same states: mj_step x substeps, with the step's last ctrl
        t_phys = 0.0
        for s in states:
            mujoco.mj_setState(model, data, s, _STATE)
            t0 = time.perf_counter()
            for _ in range(out["n_substeps"]):
                mujoco.mj_step(model, data)
            t_phys += time.perf_counter() - t0
        out["physics_s"] = t_phys / len(states)
    env.close()
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--steps", type=int, default=300, help="control steps per state-mode row (rgb rows use a third)")
    p.add_argument("--suite", default="Goal")
    p.add_argument("--task", type=int, default=1)
    p.add_argument("--repeats", type=int, default=3, help="interleaved rounds of the state rows (median)")
    p.add_argument("--out", type=Path, default=Path("runs/bench/env_speed.json"))
    p.add_argument("--results", type=Path, default=Path("benchmarks/results/env_speed.md"))
    args = p.parse_args()
    suite = get_suite(args.suite)
    n = args.steps - args.steps % 10
    n_rgb = max(n // 3 - (n // 3) % 10, 30)
    acts = _actions(n)
    # state rows: --repeats rounds, interleaved (raw, LIBERO's step, fast), the median of each (a shared
    # machine's load drifts between rows)
    runs: dict[str, list] = {"raw": [], "slow": [], "fast": [], "split": []}
    for _ in range(args.repeats):
        runs["raw"].append(_time_raw(suite.libero_name, args.task, acts))
        runs["slow"].append(_time_env(suite.name, args.task, acts, fast=False, obs_mode="state", chunk=None))
        fast_run = _time_env(suite.name, args.task, acts, fast=True, obs_mode="state", chunk=None, record=True)
        runs["fast"].append(fast_run)
        kw = {"fast": True, "obs_mode": "state", "chunk": None, "physics": "split"}
        runs["split"].append(_time_env(suite.name, args.task, acts, **kw))
    raw_s = float(np.median(runs["raw"]))
    slow = {k: float(np.median([r[k] for r in runs["slow"]])) for k in ("step_s", "reset_s")}
    fast = {k: float(np.median([r[k] for r in runs["fast"]])) for k in ("step_s", "reset_s", "physics_s")}
    fast["n_substeps"] = runs["fast"][0]["n_substeps"]
    split = {k: float(np.median([r[k] for r in runs["split"]])) for k in ("step_s", "reset_s")}
    phys = fast["physics_s"]
    modes = {"slow": (False, "exact"), "fast": (True, "exact"), "split": (True, "split")}
    rgb = {
        m: _time_env(suite.name, args.task, acts[:n_rgb], fast=f, obs_mode="rgb+state", chunk=None, physics=ph)
        for m, (f, ph) in modes.items()
    }
    chunk = {
        m: _time_env(suite.name, args.task, _actions(n, 10), fast=f, obs_mode="rgb+state", chunk=10, physics=ph)
        for m, (f, ph) in modes.items()
    }
    nan = float("nan")
    rows = [
        ("state steps/s", 1 / raw_s, 1 / slow["step_s"], 1 / fast["step_s"], 1 / split["step_s"]),
        ("state step / physics", raw_s / phys, slow["step_s"] / phys, fast["step_s"] / phys, split["step_s"] / phys),
        ("rgb per-step steps/s", nan, *(1 / rgb[m]["step_s"] for m in modes)),
        ("rgb chunk L=10 steps/s", nan, *(1 / chunk[m]["step_s"] for m in modes)),
        ("reset (s)", nan, slow["reset_s"], fast["reset_s"], split["reset_s"]),
    ]
    head = (
        f"mujoco {mujoco.__version__}, numpy {np.__version__}, python {platform.python_version()}, "
        f"{os.cpu_count()} CPUs, MUJOCO_GL={os.environ.get('MUJOCO_GL')}; {suite.name} task {args.task}, "
        f"{n} control steps ({fast['n_substeps']} substeps each), median of {args.repeats} rounds, "
        f"physics = {phys * 1000:.2f} ms per control step"
    )
    lines = [
        head,
        "",
        "| measure | raw LIBERO | B2FFLiberoEnv, LIBERO's step | fast step, exact | fast step, split "
        "| exact / LIBERO's step | split / exact |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, r, s, f, sp in rows:
        inverse = "reset" in name or "physics" in name
        ratio, ratio2 = (s / f, f / sp) if inverse else (f / s, sp / f)
        lines.append(f"| {name} | {r:.3f} | {s:.3f} | {f:.3f} | {sp:.3f} | {ratio:.2f}x | {ratio2:.2f}x |")
    lines.append(
        f"\nfast vs raw LIBERO (state): exact {raw_s / fast['step_s']:.2f}x, split {raw_s / split['step_s']:.2f}x"
    )
    print("\n".join(lines))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        json.dumps(
            {
                "mujoco": mujoco.__version__,
                "numpy": np.__version__,
                "b2ff_gym": b2ff_gym.__version__,
                "suite": suite.name,
                "task": args.task,
                "physics_s_per_step": phys,
                "rows": [
                    {"measure": r[0], "raw": r[1], "libero_step": r[2], "fast_step": r[3], "split": r[4]} for r in rows
                ],
            },
            indent=2,
        )
    )
    stamp = datetime.datetime.now().strftime("%Y-%m-%d %H:%M")
    cmd = " ".join(["python", *sys.argv])
    with args.results.open("a") as f:
        f.write(f"\n## {stamp}: `{cmd}`\n\n" + "\n".join(lines) + "\n")
    print(f"wrote {args.out}, appended to {args.results}")


if __name__ == "__main__":
    main()
