"""Proof that the network changes nothing: the same leaderboard in-process and through ``b2ff serve``
(loopback), compared row for row in every field but timings and the policy's label.

    python benchmarks/remote_board.py                 # the quick board's instances (3 per suite)
    python benchmarks/remote_board.py --n 1 --publish

The server runs in this process (one torch thread, as the workers), serving the reference policy on the
board's suites; the leaderboard workers are its clients (``--policy remote,uri=ws://127.0.0.1:PORT``).
Writes both boards under ``--out``; ``--publish`` appends the verdict to
``benchmarks/results/remote_board.md``. Exits 1 when a row differs.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

import tyro
from _publish import show  # benchmarks/_publish.py


@dataclasses.dataclass(frozen=True)
class Args:
    n: int | None = None  # instances per suite (None: the quick board's)
    suites: tuple[str, ...] = ()  # default: the shipped suites
    rules: tuple[str, ...] = ()  # default: every rule and the oracle
    workers: int = 2
    out: Path = Path("runs/bench/remote_board")
    publish: bool = False


def main(args: Args) -> int:
    from b2ff_gym.jobs import load_done
    from b2ff_policy.harness import EvalConfig
    from b2ff_policy.leaderboard import LeaderboardConfig, default_suites, run_leaderboard
    from b2ff_policy.policies import PolicySpec
    from b2ff_policy.remote.server import PolicyServer, ServeConfig
    from b2ff_policy.runs import row_differences, row_key, set_torch_threads

    set_torch_threads(1)
    suites = tuple(args.suites) or tuple(default_suites(PolicySpec.parse("reference")))
    base = LeaderboardConfig(
        suites=suites, n=args.n, workers=args.workers, qualitative=0, eval=EvalConfig(rules=args.rules)
    )
    t0 = time.perf_counter()
    run_leaderboard(dataclasses.replace(base, out=args.out / "local"))
    t_local = time.perf_counter() - t0
    with PolicyServer(ServeConfig(policy="reference", suites=suites, port=0)) as srv:
        t0 = time.perf_counter()
        run_leaderboard(dataclasses.replace(base, policy=f"remote,uri={srv.uri}", out=args.out / "remote"))
        t_remote = time.perf_counter() - t0
    a = load_done(args.out / "local" / "episodes.jsonl", row_key)
    b = load_done(args.out / "remote" / "episodes.jsonl", row_key)
    diff = row_differences(a, b)
    policy_s = [sum(r.get("policy_seconds", 0.0) for r in rows.values()) for rows in (a, b)]
    lines = [
        f"- suites {', '.join(suites)}, n = {args.n if args.n is not None else 'quick'} per suite, rules "
        f"{', '.join(args.rules) or 'all'}; {len(a)} in-process rows, {len(b)} served rows",
        f"- **{len(a) - len([d for d in diff if 'only in' not in d])} of {len(a)} rows equal** in every field but "
        f"timings and the policy label; {len(diff)} differ",
        f"- wall: in-process {t_local:.0f} s, served {t_remote:.0f} s; time in policy calls: {policy_s[0]:.1f} s "
        f"in-process, {policy_s[1]:.1f} s served",
        *[f"  - differs: {d}" for d in diff[:20]],
    ]
    show("remote_board", "\n".join(lines), args.publish)
    return 1 if diff else 0


if __name__ == "__main__":
    sys.exit(main(tyro.cli(Args)))
