"""Speed of the B2FF machinery, CPU (paper App. D, "Selector Cost and Test-Time Overhead"):

- wrapper overhead per chunk: ``RecoveryWrapper.step`` (nominal) vs ``policy.predict`` directly;
- per trigger: candidate construction (with tail extension) + each rule's ``select``;
- throughput: leaderboard instances (all rules + oracle) per hour with 1 vs 2 workers, and with
  shared-prefix branching off (each rule from reset; the oracle always branches): wall time and sim
  steps executed vs independent episodes.

    python benchmarks/recovery_speed.py                     # writes runs/bench/recovery_speed.json
    python benchmarks/recovery_speed.py --throughput-n 0    # skip the (minutes-long) throughput part
    python benchmarks/recovery_speed.py --publish           # + a table in benchmarks/results/recovery_speed.md

Observations come from a real Object env (no renderer); the reference policy is the shipped one.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import tyro
from _publish import publish  # benchmarks/_publish.py


@dataclasses.dataclass(frozen=True)
class Args:
    policy: str = "reference"  # policy spec (b2ff_policy.policies), on Object
    repeats: int = 300  # timed calls per measurement
    throughput_n: int = 6  # instances per throughput run (0: skip)
    out: Path = Path("runs/bench/recovery_speed.json")
    publish: bool = False  # append a table to benchmarks/results/recovery_speed.md


def _time(fn, repeats: int) -> dict[str, float]:
    fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t0) * 1e3)
    return {"median_ms": round(statistics.median(ts), 4), "p90_ms": round(sorted(ts)[int(0.9 * len(ts))], 4)}


def main(args: Args) -> None:
    import torch

    from b2ff_gym.env import B2FFLiberoEnv
    from b2ff_policy.bank import BankConfig, FamiliarFutureBank
    from b2ff_policy.harness import EvalConfig
    from b2ff_policy.leaderboard import LeaderboardConfig, run_leaderboard
    from b2ff_policy.policies import make_policy
    from b2ff_policy.protocol import TaskInfo, capabilities, reset_policy
    from b2ff_policy.recovery import RecoveryWrapper
    from b2ff_policy.rules import RecoveryContext, deployable_rules, make_rule
    from b2ff_policy.triggers import make_trigger

    torch.set_num_threads(1)
    policy = make_policy(args.policy, "Object")
    mode = capabilities(policy).obs_mode
    env = B2FFLiberoEnv("Object", obs_mode=mode, task_id=0, action_chunk=policy.chunk_length)
    obs0, info = env.reset(options={"init_state_id": 0})
    task = TaskInfo.from_info(info, suite="Object")
    reset_policy(policy, info["instruction"], seed=0, task=task)
    obs = obs0
    for _ in range(3):
        obs, *_ = env.step(policy.predict(obs)[1])
    env.close()
    res: dict = {"policy": args.policy, "torch_threads": 1}

    # wrapper overhead per nominal chunk (the bank is built at the first step, outside the timing)
    w = RecoveryWrapper(policy, make_rule("no-fix"), make_trigger("controlled"))
    w.reset(info["instruction"], seed=0, task=task)
    w.step(obs0, {})
    direct = _time(lambda: policy.predict(obs), args.repeats)
    wrapped = _time(lambda: w.step(obs, {}), args.repeats)
    res["per_chunk"] = {
        "policy.predict": direct,
        "wrapper.step (nominal)": wrapped,
        "overhead_ms": round(wrapped["median_ms"] - direct["median_ms"], 4),
    }

    # per trigger: C_f (tail extension past the bank included: f = 10 needs v_14) + each rule's select
    cfg = BankConfig()
    bank = FamiliarFutureBank.build(policy, obs0, cfg.size)
    per_rule = {}
    hist = [obs0, obs, obs, obs]
    for f in (5, 10):

        def cands(f: int = f) -> list:
            b = FamiliarFutureBank(policy, bank.origin, list(bank.milestones))
            return b.candidates(f, cfg.offsets)

        per_rule[f"candidates f={f}"] = _time(cands, args.repeats)
    cs = bank.candidates(5, cfg.offsets)
    for name in deployable_rules():
        if name == "b2ff":  # the learned selector is timed with its selector by benchmarks/selector_speed.py
            continue
        rule = make_rule(name)

        def sel(rule=rule) -> None:
            rule.select(RecoveryContext(policy, 5, obs, hist, cs, np.random.default_rng(0)))

        per_rule[f"select {name}"] = _time(sel, args.repeats)
    res["per_trigger"] = per_rule

    # throughput: the same instances with 1 and 2 workers (fresh output dirs)
    if args.throughput_n > 0:
        tp = {}
        for workers, branching in ((1, "auto"), (2, "auto"), (2, "off")):
            out = Path(f"runs/bench/recovery_speed_w{workers}_{branching}")
            shutil.rmtree(out, ignore_errors=True)
            t0 = time.perf_counter()
            sm = run_leaderboard(
                LeaderboardConfig(
                    n=args.throughput_n,
                    workers=workers,
                    qualitative=0,
                    out=out,
                    policy=args.policy,
                    suites=("Object",),
                    eval=EvalConfig(branching=branching),
                )
            )
            wall = time.perf_counter() - t0
            tp[f"{workers}_workers_branching_{branching}"] = {
                "instances": args.throughput_n,
                "rules": len(sm["rules"]),
                "wall_s": round(wall, 1),
                "instances_per_hour": round(3600 * args.throughput_n / wall, 1),
                "episodes_per_hour": round(3600 * args.throughput_n * len(sm["rules"]) / wall, 1),
                "sim_steps": sm["sim_steps"],
            }
        res["throughput"] = tp
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=1) + "\n")
    print(json.dumps(res, indent=1))
    if args.publish:
        print(f"appended to {publish('recovery_speed', _markdown(res), sys.argv)}")


def _markdown(res: dict) -> str:
    lines = [f"- policy `{res['policy']}` on Object, {res['torch_threads']} torch thread", ""]
    lines += ["| measurement | median ms | p90 ms |", "|---|---|---|"]
    for part in ("per_chunk", "per_trigger"):
        for k, v in res[part].items():
            if isinstance(v, dict):
                lines.append(f"| {k} | {v['median_ms']} | {v['p90_ms']} |")
    lines.append(f"| wrapper overhead per chunk | {res['per_chunk']['overhead_ms']} | |")
    if "throughput" in res:
        lines += ["", "| throughput | instances x rules | wall s | instances/h | sim steps executed / independent |"]
        lines.append("|---|---|---|---|---|")
        for k, v in res["throughput"].items():
            st = v["sim_steps"]
            steps = f"{st['executed']:,} / {st['independent']:,}"
            runs = f"{v['instances']} x {v['rules']}"
            lines.append(f"| {k} | {runs} | {v['wall_s']} | {v['instances_per_hour']} | {steps} |")
    return "\n".join(lines)


if __name__ == "__main__":
    main(tyro.cli(Args))
