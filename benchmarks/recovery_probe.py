"""Recovery probe: success of (checkpoint, rule) pairs on injected instances (issue 4: choose the milestone
representation and the hindsight horizon on ``train`` instances, never on ``test``).

    python benchmarks/recovery_probe.py --suite Object --checkpoints runs/policy/Object --rules no-fix fixed-current
    python benchmarks/recovery_probe.py --suite Object --checkpoints ckptA ckptB --n 30

One JSONL line per episode in ``runs/bench/recovery_probe.jsonl`` (resumable by (checkpoint, rule,
instance, seed)); prints success per (checkpoint, rule) and failure type.
"""

from __future__ import annotations

import dataclasses
from collections import defaultdict
from pathlib import Path

import tyro
from _resumable import load_done, run_jobs


@dataclasses.dataclass(frozen=True)
class Args:
    suite: str = "Object"
    checkpoints: tuple[Path, ...] = (Path("b2ff_policy/checkpoints/Object"),)  # ReferencePolicy dirs
    rules: tuple[str, ...] = ("no-fix", "fixed-current", "replan")  # registered rule names
    split: str = "train"  # instances used to choose (train), never test
    n: int = 30  # instances of the split, balanced over failure types (the first of each type, interleaved)
    seed: int = 0
    workers: int = 2
    out: Path = Path("runs/bench/recovery_probe.jsonl")


def _run(job: tuple[str, str, str, list[dict], int]) -> list[dict]:
    import torch

    from b2ff_gym.env import B2FFLiberoEnv
    from b2ff_policy.harness import run_recovery_episode
    from b2ff_policy.recovery import RecoveryWrapper
    from b2ff_policy.reference.policy import ReferencePolicy
    from b2ff_policy.rules import make_rule
    from b2ff_policy.triggers import make_trigger

    torch.set_num_threads(1)
    ckpt, rule, suite, insts, seed = job
    policy = ReferencePolicy.load(ckpt)
    env = B2FFLiberoEnv(suite, inject=True, obs_mode="state", action_chunk=policy.chunk_length)
    w = RecoveryWrapper(policy, make_rule(rule), make_trigger("controlled"))
    rows = []
    for inst in insts:
        rows.append({"checkpoint": ckpt, **run_recovery_episode(env, w, inst, seed=seed)})
    env.close()
    return rows


def balanced(insts: list[dict], n: int) -> list[dict]:
    """The first ``n`` recoverable instances taken round-robin over failure types (split files are
    ordered by type, so a plain prefix would hold one type only)."""
    by_type: dict[str, list[dict]] = defaultdict(list)
    for i in insts:
        if i.get("recoverable", True):
            by_type[i["failure"]["type"]].append(i)
    out: list[dict] = []
    queues = [by_type[t] for t in sorted(by_type)]
    while len(out) < n and any(queues):
        for q in queues:
            if q and len(out) < n:
                out.append(q.pop(0))
    return out


def _key(r: dict) -> tuple:
    return (r["checkpoint"], r["rule"], r["instance"], r["seed"])


def main(args: Args) -> None:
    from b2ff_gym.instances import load_instances

    insts = balanced(load_instances(args.suite, args.split), args.n)
    done = load_done(args.out, _key)
    jobs = []
    for ck in args.checkpoints:
        for rule in args.rules:
            todo = [i for i in insts if (str(ck), rule, i["id"], args.seed) not in done]
            jobs += [(str(ck), rule, args.suite, todo[k : k + 5], args.seed) for k in range(0, len(todo), 5)]
    total = sum(len(j[3]) for j in jobs)
    run_jobs(args.out, _run, jobs, total, workers=args.workers, desc="recovery episodes", key=_key, done=done)
    ids = {i["id"] for i in insts}
    table: dict[tuple[str, str], dict[str, list[bool]]] = defaultdict(lambda: defaultdict(list))
    for (ck, rule, iid, seed), r in done.items():
        if iid in ids and seed == args.seed and ck in {str(c) for c in args.checkpoints} and rule in args.rules:
            table[(ck, rule)]["all"].append(r["success"])
            table[(ck, rule)][r["type"]].append(r["success"])
    types = ["all", "gripper_xy", "object_xy", "object_laydown"]
    print("| checkpoint | rule | " + " | ".join(types) + " |")
    print("|---|---|" + "---|" * len(types))
    for (ck, rule), v in sorted(table.items()):
        cells = [f"{sum(v[t]) / len(v[t]):.0%} ({len(v[t])})" if v[t] else "-" for t in types]
        print(f"| {ck} | {rule} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main(tyro.cli(Args))
