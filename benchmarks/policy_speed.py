"""Per-call CPU latency of a foresight policy: predict, act, imagine, encode, and a 12-milestone
familiar-future bank (paper App. D, "Selector Cost and Test-Time Overhead": joint 7.47 s, action-only
2.15 s, bank 190 s on a GPU).

    python benchmarks/policy_speed.py --suite Object --policy reference [--publish]

Observations come from a real env reset (no renderer). Writes ``runs/bench/policy_speed.json``; with
``--publish`` appends a table, with the command and date, to ``benchmarks/results/policy_speed.md``.
"""

from __future__ import annotations

import dataclasses
import json
import statistics
import sys
import time
from pathlib import Path

import tyro
from _publish import publish  # benchmarks/_publish.py


@dataclasses.dataclass(frozen=True)
class Args:
    suite: str = "Object"
    policy: str = "reference"  # policy spec (b2ff_policy.policies)
    task_id: int = 0
    repeats: int = 200  # timed calls per method
    bank_size: int = 12  # M (paper Sec. 4.1)
    threads: int = 1  # torch CPU threads
    out: Path = Path("runs/bench/policy_speed.json")
    publish: bool = False  # append a table to benchmarks/results/policy_speed.md


def _time(fn, repeats: int) -> dict[str, float]:
    fn()  # warm-up
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t0) * 1e3)
    return {"median_ms": round(statistics.median(ts), 3), "p90_ms": round(sorted(ts)[int(0.9 * len(ts))], 3)}


def main(args: Args) -> None:
    import torch

    from b2ff_gym.env import B2FFLiberoEnv
    from b2ff_policy.policies import PolicySpec, fingerprint, make_policy
    from b2ff_policy.protocol import TaskInfo, capabilities, reset_policy

    torch.set_num_threads(args.threads)
    p = make_policy(args.policy, args.suite)
    mode = capabilities(p).obs_mode
    env = B2FFLiberoEnv(args.suite, obs_mode=mode, task_id=args.task_id, action_chunk=p.chunk_length)
    obs, info = env.reset(seed=0, options={"init_state_id": 0})
    reset_policy(p, info["instruction"], seed=0, task=TaskInfo.from_info(info, suite=env.suite.name))
    v, _ = p.predict(obs)

    def bank() -> None:
        m = p.milestone_from_obs(obs)
        for _ in range(args.bank_size):
            m = p.imagine(m)

    res = {
        "policy": PolicySpec.parse(args.policy).label(env.suite.name),
        "policy_sha": fingerprint(p)["sha"],
        "threads": args.threads,
        "predict": _time(lambda: p.predict(obs), args.repeats),
        "act": _time(lambda: p.act(obs, v), args.repeats),
        "imagine": _time(lambda: p.imagine(v), args.repeats),
        "encode": _time(lambda: p.encode(obs), args.repeats),
        f"bank_{args.bank_size}": _time(bank, max(10, args.repeats // 10)),
        "milestone_bytes": v.nbytes,
        "bank_bytes": v.nbytes * args.bank_size,
    }
    env.close()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=1) + "\n")
    print(json.dumps(res, indent=1))
    if args.publish:
        print(f"appended to {publish('policy_speed', _markdown(res), sys.argv)}")


def _markdown(res: dict) -> str:
    lines = [
        f"- policy `{res['policy']}` (fingerprint `{res['policy_sha']}`), {res['threads']} torch thread(s); "
        f"milestone {res['milestone_bytes']} bytes, bank {res['bank_bytes']} bytes",
        "",
        "| call | median ms | p90 ms |",
        "|---|---|---|",
    ]
    for k, v in res.items():
        if isinstance(v, dict):
            lines.append(f"| {k} | {v['median_ms']} | {v['p90_ms']} |")
    return "\n".join(lines)


if __name__ == "__main__":
    main(tyro.cli(Args))
