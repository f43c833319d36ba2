"""Where a board instance and a label instance spend their wall time, under physics exact and split.

    python benchmarks/profile_board.py [--suite Goal] [--board-instances goal-test-000 goal-test-050 ...]
        [--label-instance goal-train-000] [--draws 4] [--physics exact split] [--publish]

Per physics mode, in this process, on the reference policy:

* **board**: ``test`` instances (default: the first of each failure type), the quick board's rules (every
  deployable rule and the oracle), K = 1;
* **labels**: one ``train`` instance, ``collect-labels``' rules (no-fix and the oracle), K = ``--draws``;

each run once without a profiler (its wall time) and once under cProfile (where the time goes; cProfile's
per-call overhead inflates Python functions against MuJoCo's C calls, so shares are read from it and
seconds from the plain run). The profile is grouped by what the code does: MuJoCo's own calls by name,
the controller maths, the observables, the success check (LIBERO's predicates), the policy, snapshot /
restore, the injection, the model build, writing; and the same phases as cumulative seconds. A second
table times each MuJoCo stage and each controller per substep on states the runs visited: the floor of
what a split step must still compute. Worker start (a fresh process: imports, the policy, the env and
its first model) is timed in a subprocess. Writes ``runs/bench/profile_board.json``; ``--publish``
appends the tables to ``benchmarks/results/profile.md``.
"""

from __future__ import annotations

import argparse
import cProfile
import json
import pstats
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import mujoco
import numpy as np
from _publish import show

from b2ff_gym.env import B2FFLiberoEnv
from b2ff_gym.fast_step import _RobotBinding
from b2ff_gym.instances import load_instances
from b2ff_policy import oracle_data
from b2ff_policy.harness import EvalConfig, instance_options, run_instance
from b2ff_policy.policies import make_policy
from b2ff_policy.protocol import env_kwargs
from b2ff_policy.rules import deployable_rules
from b2ff_policy.runs import one_torch_thread

_STATE = mujoco.mjtState.mjSTATE_INTEGRATION
LABEL_RULES = ("no-fix", "oracle")
BOARD_RULES = (*(r for r in deployable_rules() if r not in ("b2ff", "b2ff-abstain")), "b2ff", "oracle")

# (category, predicate on (file, function name)) for cProfile's own time, first match wins
CATEGORIES: list[tuple[str, object]] = [
    ("MuJoCo mj_forward (full forward)", lambda f, n: n == "mj_forward"),
    ("MuJoCo mj_forwardSkip (acceleration stage again)", lambda f, n: n == "mj_forwardSkip"),
    ("MuJoCo mj_step1 (position, velocity)", lambda f, n: n == "mj_step1"),
    ("MuJoCo mj_step2 (acceleration, integration)", lambda f, n: n == "mj_step2"),
    ("MuJoCo mj_step (a full step)", lambda f, n: n == "mj_step"),
    ("MuJoCo kinematics for the controller (jacSite, fullM)", lambda f, n: n in ("mj_jacSite", "mj_fullM")),
    ("MuJoCo other calls (mostly the model compile of a task switch)", lambda f, n: f.startswith("mujoco")),
    (
        "controller maths (OSC, gripper)",
        lambda f, n: (
            "robosuite/controllers" in f
            or "control_utils" in f
            or "b2ff_gym/osc.py" in f
            or "grippers" in f
            or "single_arm.py" in f
            or "numba" in f
            or ("fast_step.py" in f and n in ("update", "_osc_torques", "control", "hold", "torques", "holder"))
        ),
    ),
    ("observables", lambda f, n: "observables.py" in f or n in ("_get_observations", "_update_observables")),
    (
        "success check (LIBERO predicates)",
        lambda f, n: (
            "libero/libero/envs/predicates" in f
            or "object_states" in f
            or n in ("_check_success", "_post_process", "_post_action")
        ),
    ),
    ("policy (torch, reference model)", lambda f, n: "torch" in f or "b2ff_policy/reference" in f),
    ("snapshot / restore (copies)", lambda f, n: "b2ff_gym/snapshot.py" in f or f.endswith("copy.py")),
    ("injection search (push, guards)", lambda f, n: "b2ff_gym/inject.py" in f or "b2ff_gym/failures.py" in f),
    ("fast step bookkeeping", lambda f, n: "fast_step.py" in f),
    ("model build (robosuite / LIBERO XML)", lambda f, n: "robosuite/models" in f or "xml" in f or "libero" in f),
]
# phases as cumulative seconds (they nest: injection runs control steps, a branch restores)
PHASES = {
    "model build (B2FFLiberoEnv._load_task)": ("env.py", "_load_task"),
    "injection (inject_failure)": ("inject.py", "inject_failure"),
    "snapshot (env.snapshot)": ("env.py", "snapshot"),
    "restore (env.restore)": ("env.py", "restore"),
    "control steps (LIBERO step)": ("fast_step.py", "step"),
    "policy calls (RecoveryWrapper.step)": ("recovery.py", "step"),
}


def _category(file: str, name: str) -> str:
    if file == "~" and name.startswith("<built-in method "):  # C functions: "<built-in method mod.name>"
        file, _, name = name[len("<built-in method ") : -1].rpartition(".")
    for cat, pred in CATEGORIES:
        if pred(file, name):  # type: ignore[operator]
            return cat
    return "other Python (env, harness, wrapper glue)"


def _run(env, policy, insts: list[dict], rules: tuple[str, ...], draws: int, want: bool) -> tuple[list, float]:
    cfg = EvalConfig(rules=rules, draws=draws)
    t = time.perf_counter()
    rows = [r for inst in insts for r in run_instance(env, policy, inst, cfg, want_context=want)]
    return rows, time.perf_counter() - t


def _write_seconds(rows: list[dict]) -> float:
    """What storing this instance costs: its rows as JSON lines and the oracle's HDF5 sample."""
    t = time.perf_counter()
    with tempfile.TemporaryDirectory() as d:
        with open(Path(d) / "episodes.jsonl", "a") as f:
            for r in rows:
                ctx = r.pop("_context", None)
                f.write(json.dumps(r, default=str) + "\n")
                if ctx is not None:
                    oracle_data.write_sample(Path(d) / "o.hdf5", r["instance"], 0, ctx, {"suite": r["suite"]})
    return time.perf_counter() - t


def profile_one(env, policy, insts: list[dict], rules: tuple[str, ...], draws: int) -> dict:
    """Wall time (plain run), the profile's shares, the phases, and the step counts of ``insts`` (of one
    task each or several: a task switch is a model build, and is counted as one)."""
    _run(env, policy, insts[-1:], rules[:1], 1, False)  # warm: numba compiled, policy loaded
    substeps = 0
    t = time.perf_counter()
    rows = []
    for inst in insts:  # the fast step's counters live on the task's env: read them per instance
        env.reset(seed=0, options=instance_options(inst))
        fast = env.raw_env.env._b2ff_fast_step
        before = fast.stats["substeps"]
        rows += _run(env, policy, [inst], rules, draws, True)[0]
        substeps += fast.stats["substeps"] - before
    wall = time.perf_counter() - t
    write = _write_seconds([dict(r) for r in rows])
    prof = cProfile.Profile()
    prof.enable()
    _run(env, policy, insts, rules, draws, True)
    prof.disable()
    st = pstats.Stats(prof).stats  # (file, line, name) -> (cc, nc, tottime, cumtime, callers)
    total = sum(v[2] for v in st.values())
    cats: dict[str, float] = {}
    for (file, _, name), v in st.items():
        c = _category(file, name)
        cats[c] = cats.get(c, 0.0) + v[2]
    phases = {}
    for label, (file, name) in PHASES.items():
        phases[label] = sum(v[3] for (f, _, n), v in st.items() if n == name and f.endswith(file))
    return {
        "wall": wall,
        "rows": len(rows),
        "substeps": substeps,
        "control_steps": substeps // 25,
        "policy_seconds": sum(r.get("policy_seconds") or 0.0 for r in rows),
        "write_seconds": write,
        "profiled_total": total,
        "shares": {k: v / total for k, v in sorted(cats.items(), key=lambda kv: -kv[1])},
        "phases_profiled": phases,
        "success": [r["success"] for r in rows],
    }


def _timeit(fn, n: int) -> float:
    t = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t) / n


def per_substep(env, states: list[np.ndarray]) -> dict[str, float]:
    """Microseconds per call, averaged over ``states`` (substep starts the runs visited)."""
    raw = env.raw_env.env
    model = raw.sim.model._model
    data = mujoco.MjData(model)
    robot = raw.robots[0]
    binding = _RobotBinding.current(robot)
    out: dict[str, list[float]] = {}

    def add(k: str, v: float) -> None:
        out.setdefault(k, []).append(v * 1e6)

    live = raw.sim.data._data
    saved = np.empty(mujoco.mj_stateSize(model, _STATE))
    mujoco.mj_getState(model, live, saved, _STATE)
    reps = 20
    for s in states:
        mujoco.mj_setState(model, data, s, _STATE)

        def reset(s: np.ndarray = s) -> None:
            mujoco.mj_setState(model, data, s, _STATE)

        def step() -> None:
            reset()
            mujoco.mj_step(model, data)

        add("mj_step (pure physics, with its state reset)", _timeit(step, reps))
        add("state reset (subtracted)", _timeit(reset, reps))
        add("mj_step1 (position, velocity)", _timeit(lambda: mujoco.mj_step1(model, data), reps))
        add("mj_forward (full forward)", _timeit(lambda: mujoco.mj_forward(model, data), reps))
        add(
            "acceleration stage alone (mj_forwardSkip vel)",
            _timeit(lambda: mujoco.mj_forwardSkip(model, data, int(mujoco.mjtStage.mjSTAGE_VEL), 0), reps),
        )

        def step2() -> None:
            reset()
            mujoco.mj_step1(model, data)
            mujoco.mj_step2(model, data)

        add("mj_step1 + mj_step2 (with its state reset)", _timeit(step2, reps))
        # the controllers on this state (the live env's data: the robot's bindings read it)
        mujoco.mj_setState(model, live, s, _STATE)
        mujoco.mj_forward(model, live)
        fast = raw._b2ff_fast_step
        fast._in_substep, mode = True, fast.physics  # the controller's forward: none (split's substep)
        fast.physics = "split"

        def exact_law(c=robot.controller) -> None:
            c.new_update = True
            c.run_controller()

        try:
            add("controller: robosuite's OSC (kinematics read + law)", _timeit(exact_law, reps))
        finally:
            fast._in_substep, fast.physics = False, mode
        if binding is not None and binding.holder is not None:
            grip = np.array(robot.gripper.current_action)
            hold = binding.holder(np.zeros(robot.action_dim))
            add("controller: compiled OSC + gripper (split)", _timeit(hold, reps))
            robot.gripper.current_action = grip
    mujoco.mj_setState(model, live, saved, _STATE)
    mujoco.mj_forward(model, live)
    mujoco.mj_setState(model, live, saved, _STATE)
    res = {k: float(np.mean(v)) for k, v in out.items()}
    r = res.pop("state reset (subtracted)")
    res["mj_step (pure physics)"] = res.pop("mj_step (pure physics, with its state reset)") - r
    res["mj_step1 + mj_step2"] = res.pop("mj_step1 + mj_step2 (with its state reset)") - r
    return res


def task_switches(suite: str, physics: str, n: int = 4) -> dict[str, float]:
    """Median seconds of a reset that switches between two tasks: a model build (``task_cache=1``), and
    back to a kept model (``task_cache=2``)."""
    out = {}
    for cache in (1, 2):
        env = B2FFLiberoEnv(suite, obs_mode="state", physics=physics, task_cache=cache)
        env.reset(seed=0, options={"task_id": 0, "init_state_id": 0})
        env.reset(seed=0, options={"task_id": 1, "init_state_id": 0})
        times = []
        for k in range(n):
            t = time.perf_counter()
            env.reset(seed=0, options={"task_id": k % 2, "init_state_id": 0})
            times.append(time.perf_counter() - t)
        env.close()
        out["build (task_cache=1)" if cache == 1 else "kept model (task_cache=2)"] = float(np.median(times))
    return out


def worker_start(suite: str) -> dict[str, float]:
    """A fresh process: imports, the reference policy, the env and its first task model."""
    code = f"""
import json, time
t0 = time.perf_counter()
from b2ff_gym.env import B2FFLiberoEnv
from b2ff_policy.policies import make_policy
from b2ff_policy.protocol import env_kwargs
t1 = time.perf_counter()
p = make_policy("reference", {suite!r})
t2 = time.perf_counter()
env = B2FFLiberoEnv({suite!r}, inject=True, **env_kwargs(p))
env.reset(seed=0, options={{"task_id": 0, "init_state_id": 0}})
t3 = time.perf_counter()
print(json.dumps({{"imports": t1 - t0, "policy": t2 - t1, "env + first model": t3 - t2}}))
"""
    t = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    res = json.loads(out.stdout.strip().splitlines()[-1])
    res["process (wall, incl. interpreter start)"] = time.perf_counter() - t
    return res


def _record_states(env, policy, inst: dict, n: int) -> list[np.ndarray]:
    """Substep start states of no-fix on ``inst`` (every 5th substep, ``n`` of them)."""
    env.reset(seed=0, options=instance_options(inst))  # its task's model, before the hook is set on it
    model = env.raw_env.env.sim.model._model
    data = env.raw_env.env.sim.data._data
    fast = env.raw_env.env._b2ff_fast_step
    states: list[np.ndarray] = []

    def hook(_f) -> None:
        if fast.stats["substeps"] % 5 == 0 and len(states) < n:
            s = np.empty(mujoco.mj_stateSize(model, _STATE))
            mujoco.mj_getState(model, data, s, _STATE)
            states.append(s)

    fast.substep_hook = hook
    try:
        _run(env, policy, [inst], ("no-fix",), 1, False)
    finally:
        fast.substep_hook = None
    return states


def _table(results: dict, micro: dict, start: dict, args: argparse.Namespace, switch: dict) -> str:
    modes = list(results)
    lines = [
        f"Suite {args.suite}; board instances {', '.join(f'`{i}`' for i in args.board_instances)} (one per failure "
        f"type; rules: {', '.join(BOARD_RULES)}; K = 1), "
        f"label instance `{args.label_instance}` (no-fix + oracle, K = {args.draws}); reference policy; one "
        "process. Wall: a plain run; shares: the same run under cProfile (its overhead inflates Python calls).",
        "",
        "| run | physics | wall s | rows | control steps | ms / control step | policy s | writing s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for run in ("board", "labels"):
        for m in modes:
            r = results[m][run]
            lines.append(
                f"| {run} | {m} | {r['wall']:.1f} | {r['rows']} | {r['control_steps']} | "
                f"{1e3 * r['wall'] / max(1, r['control_steps']):.2f} | {r['policy_seconds']:.2f} | "
                f"{r['write_seconds']:.3f} |"
            )
    cats = sorted({c for m in modes for run in ("board", "labels") for c in results[m][run]["shares"]})
    lines += ["", "Share of the profiled time:", ""]
    head = [f"{run} {m}" for run in ("board", "labels") for m in modes]
    lines += ["| where | " + " | ".join(head) + " |", "|---|" + "---|" * len(head)]
    order = sorted(
        cats, key=lambda c: -max(results[m][run]["shares"].get(c, 0.0) for m in modes for run in ("board", "labels"))
    )
    for c in order:
        vals = [f"{100 * results[m][run]['shares'].get(c, 0.0):.1f} %" for run in ("board", "labels") for m in modes]
        lines.append(f"| {c} | " + " | ".join(vals) + " |")
    lines += ["", "Phases (cumulative profiled seconds; they nest):", ""]
    lines += ["| phase | " + " | ".join(head) + " |", "|---|" + "---|" * len(head)]
    for p in PHASES:
        vals = [f"{results[m][run]['phases_profiled'][p]:.2f}" for run in ("board", "labels") for m in modes]
        lines.append(f"| {p} | " + " | ".join(vals) + " |")
    lines += ["", f"Per substep (μs, mean over {args.states} substep states of no-fix, first board instance):", ""]
    lines += ["| call | μs |", "|---|---|"]
    for k, v in micro.items():
        lines.append(f"| {k} | {v:.1f} |")
    floor = micro["mj_step1 + mj_step2"] + micro.get("controller: compiled OSC + gripper (split)", 0.0)
    pure = micro["mj_step (pure physics)"]
    lines += [
        "",
        f"Split's floor per substep (mj_step1 + mj_step2 + the compiled controller): {floor:.1f} μs, "
        f"{floor / pure:.2f}x the pure physics (mj_step, {pure:.1f} μs); +10 %: "
        f"{1.1 * floor:.1f} μs = {25 * 1.1 * floor / 1e3:.2f} ms per control step of 25 substeps.",
    ]
    for m in modes:
        r = results[m]["board"]
        per = 1e6 * r["wall"] / max(1, r["substeps"])
        lines.append(
            f"- {m}: {per:.0f} μs of board wall per substep ({per / pure:.2f}x pure physics), everything included."
        )
    lines += ["", "Worker start (a fresh process): " + ", ".join(f"{k} {v:.2f} s" for k, v in start.items()) + "."]
    lines += ["", "Task switch (a reset onto the other of two tasks, median of 4): " + ", ".join(
        f"{k} {v:.2f} s" for k, v in switch.items()) + "."]  # fmt: skip
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--suite", default="Goal")
    p.add_argument("--board-instances", nargs="+", default=["goal-test-000", "goal-test-050", "goal-test-100"])
    p.add_argument("--label-instance", default="goal-train-000")
    p.add_argument("--draws", type=int, default=4)
    p.add_argument("--physics", nargs="+", default=["exact", "split"])
    p.add_argument("--states", type=int, default=60)
    p.add_argument("--out", type=Path, default=Path("runs/bench/profile_board.json"))
    p.add_argument("--publish", action="store_true")
    args = p.parse_args()
    one_torch_thread()
    by_id = {i["id"]: i for sp in ("test", "train") for i in load_instances(args.suite, sp)}
    board_insts, label_inst = [by_id[i] for i in args.board_instances], by_id[args.label_instance]
    policy = make_policy("reference", args.suite)
    results: dict[str, dict] = {}
    env = None
    for mode in args.physics:
        env = B2FFLiberoEnv(args.suite, inject=True, physics=mode, **env_kwargs(policy))
        results[mode] = {
            "board": profile_one(env, policy, board_insts, BOARD_RULES, 1),
            "labels": profile_one(env, policy, [label_inst], LABEL_RULES, args.draws),
        }
        if mode != args.physics[-1]:
            env.close()
    assert env is not None
    micro = per_substep(env, _record_states(env, policy, board_insts[0], args.states))
    env.close()
    start = worker_start(args.suite)
    switch = task_switches(args.suite, args.physics[-1])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    doc = {"runs": results, "per_substep_us": micro, "worker_start": start, "task_switch_s": switch}
    args.out.write_text(json.dumps(doc, indent=1))
    show("profile", _table(results, micro, start, args, switch), args.publish)


if __name__ == "__main__":
    main()
