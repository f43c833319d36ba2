"""The learned selector's overhead per trigger on CPU (paper App. D, "Selector Cost and Test-Time
Overhead": 7.27 ms on GPU; our target <= 2 ms): candidate construction (C_f from the bank, with tail
extension) + encoding + one selector forward, i.e. what the ``b2ff`` rule adds when recovery starts.

    python benchmarks/selector_speed.py                       # the shipped selector, Object
    python benchmarks/selector_speed.py --rule b2ff-abstain --publish
    python benchmarks/selector_speed.py --selector runs/selector --suite Goal --publish

Without a selector trained for the policy it times an untrained one of the same architecture (the
cost does not depend on the weights) and says so. One torch thread, as in the leaderboard workers.
"""

from __future__ import annotations

import dataclasses
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import tyro
from _publish import show  # benchmarks/_publish.py


@dataclasses.dataclass(frozen=True)
class Args:
    suite: str = "Object"
    policy: str = "reference"  # policy spec (b2ff_policy.policies)
    selector: Path | None = None  # default: the rule's shipped one (b2ff_policy/checkpoints/selectors/)
    rule: str = "b2ff"  # b2ff | b2ff-abstain
    repeats: int = 300
    out: Path = Path("runs/bench/selector_speed.json")
    publish: bool = False  # append a table to benchmarks/results/selector_speed.md


def _untrained(policy, suite: str, where: Path) -> Path:
    from b2ff_policy.policies import fingerprint
    from b2ff_policy.selector.config import SelectorConfig, config_dict
    from b2ff_policy.selector.model import Selector
    from b2ff_policy.selector.train import save_selector

    cfg = SelectorConfig(input_dims=((suite, int(policy.feature_dim)),))
    meta = {"model": config_dict(cfg), "lineage": {"policy_sha": {suite: [fingerprint(policy)["sha"]]}}}
    return save_selector(Selector(cfg), meta, where)


def main(args: Args) -> None:
    import torch

    from b2ff_gym.env import B2FFLiberoEnv
    from b2ff_gym.suites import get_suite
    from b2ff_policy.bank import BankConfig, FamiliarFutureBank
    from b2ff_policy.policies import make_policy
    from b2ff_policy.protocol import capabilities
    from b2ff_policy.rules import RecoveryContext, make_rule
    from b2ff_policy.selector.cv import n_params
    from b2ff_policy.selector.rule import SHIPPED, SHIPPED_ABSTAIN, selector_mismatch

    torch.set_num_threads(1)
    suite = get_suite(args.suite).name
    policy = make_policy(args.policy, suite)
    shipped = SHIPPED_ABSTAIN if args.rule == "b2ff-abstain" else SHIPPED
    path, trained = args.selector or shipped, True
    tmp = tempfile.TemporaryDirectory()
    if args.selector is None and selector_mismatch(shipped, policy, suite):
        path, trained = _untrained(policy, suite, Path(tmp.name)), False
    rule = make_rule(args.rule, policy=policy, suite=suite, selector=path)
    env = B2FFLiberoEnv(suite, obs_mode=capabilities(policy).obs_mode, action_chunk=policy.chunk_length)
    obs, info = env.reset(seed=0, options={"task_id": 0, "init_state_id": 0})
    policy.reset(info["instruction"], seed=0)
    cfg = BankConfig()
    bank = FamiliarFutureBank.build(policy, obs, cfg.size)
    hist = [obs] * 4
    env.close()

    def trigger(f: int = 11) -> None:  # f = 11: C_f reaches past M = 12, so the bank's tail is extended
        b = FamiliarFutureBank(policy, bank.origin, list(bank.milestones))
        cands = b.candidates(f, cfg.offsets)
        rule.select(RecoveryContext(policy, f, obs, hist, cands, np.random.default_rng(0)))

    def build() -> None:  # candidate construction alone
        FamiliarFutureBank(policy, bank.origin, list(bank.milestones)).candidates(11, cfg.offsets)

    cands = FamiliarFutureBank(policy, bank.origin, list(bank.milestones)).candidates(11, cfg.offsets)
    ctx = RecoveryContext(policy, 11, obs, hist, cands, np.random.default_rng(0))

    def encode() -> None:  # encode(o_f), encode(H_f), encode(C_f), as the rule does
        rule.group(ctx)

    group = rule.group(ctx)

    def forward() -> None:  # the selector's scoring of the group: the rule's own
        rule.model.scores(group)

    def median_ms(fn) -> tuple[float, float]:
        fn()
        ts = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            fn()
            ts.append((time.perf_counter() - t0) * 1e3)
        return round(statistics.median(ts), 3), round(sorted(ts)[int(0.9 * len(ts))], 3)

    total = median_ms(trigger)
    parts = {k: median_ms(f)[0] for k, f in (("candidates", build), ("encode", encode), ("forward", forward))}
    res = {
        "suite": suite,
        "policy": args.policy,
        "selector": str(path) if trained else "untrained (same architecture; timing only)",
        "rule": args.rule,
        "kind": json.loads((Path(path) / "config.json").read_text()).get("linear", {}).get("kind", "App. C"),
        "parameters": n_params(rule.model),
        "median_ms": total[0],
        "p90_ms": total[1],
        "median_ms_parts": parts,
        "torch_threads": torch.get_num_threads(),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=1) + "\n")
    table = "\n".join(
        [
            "| suite | rule | selector (kind) | parameters | median ms / trigger | p90 ms | candidates | encode "
            "| scoring |",
            "|---" * 9 + "|",
            f"| {suite} | {args.rule} | {res['selector']} ({res['kind']}) | {res['parameters']:,} "
            f"| {res['median_ms']} | {res['p90_ms']} | "
            + " | ".join(str(parts[k]) for k in ("candidates", "encode", "forward"))
            + " |",
        ]
    )
    show("selector_speed", table, args.publish)


if __name__ == "__main__":
    main(tyro.cli(Args))
