"""Published results stay valid on the fast step: leaderboard rows and nominal episodes, LIBERO's step vs fast.

    .venv/bin/python benchmarks/fast_step_rows.py [--n 8] [--workers 2] [--nominal-inits 3]

Runs the same fixed sample twice in subprocesses, once with ``B2FF_FAST_STEP=0`` (LIBERO's own step,
the code that produced the published rows) and once with the fast step (the default):
  1. ``b2ff leaderboard --n N --qualitative 0`` (every registered rule and the oracle, N test instances
     per suite with a shipped checkpoint, the shipped reference policies);
  2. ``benchmarks/policy_success.py`` on tasks 0-9 of every suite, the first ``--nominal-inits`` init states.
Every row must be equal apart from timings (keys ending in ``seconds``). Prints and appends to
``benchmarks/results/fast_step_rows.md`` the wall times and the verdict.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

_TIMING = ("seconds", "wall_s", "elapsed")


def _strip(row: dict) -> dict:
    return {k: v for k, v in row.items() if not k.endswith(_TIMING)}


def _rows(path: Path, key: tuple[str, ...]) -> dict:
    rows = [json.loads(x) for x in path.read_text().splitlines() if x.strip()]
    return {tuple(str(r.get(k)) for k in key): _strip(r) for r in rows}


def _run(cmd: list[str], fast: bool) -> float:
    env = {**os.environ, "B2FF_FAST_STEP": "1" if fast else "0"}
    t = time.perf_counter()
    subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--n", type=int, default=8, help="test instances per suite on the leaderboard")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--nominal-inits", type=int, default=3)
    p.add_argument("--out", type=Path, default=Path("runs/bench/fast_step_rows"))
    p.add_argument("--results", type=Path, default=Path("benchmarks/results/fast_step_rows.md"))
    args = p.parse_args()
    b2ff = str(Path(sys.executable).with_name("b2ff"))
    here = Path(__file__).resolve().parent
    walls, verdict = {}, []
    for what in ("leaderboard", "nominal"):
        outs = {}
        for fast in (False, True):
            d = args.out / f"{what}_{'fast' if fast else 'libero'}"
            shutil.rmtree(d, ignore_errors=True)
            if what == "leaderboard":
                cmd = [b2ff, "leaderboard", "--n", str(args.n), "--qualitative", "0", "--workers", str(args.workers)]
                cmd += ["--out", str(d)]
                key = ("instance", "rule", "seed")
                rows_file = d / "episodes.jsonl"
            else:
                d.mkdir(parents=True)
                cmd = [sys.executable, str(here / "policy_success.py"), "--n-init", str(args.nominal_inits)]
                cmd += ["--workers", str(args.workers), "--out", str(d / "episodes.jsonl"), "--table", str(d / "t.md")]
                key = ("suite", "task_id", "init_state_id")
                rows_file = d / "episodes.jsonl"
            walls[(what, fast)] = _run(cmd, fast)
            outs[fast] = _rows(rows_file, key)
        same = outs[False] == outs[True]
        diff = [k for k in outs[False] if outs[True].get(k) != outs[False][k]]
        verdict.append(
            f"- {what}: {len(outs[False])} rows with LIBERO's step, {len(outs[True])} with the fast step: "
            + ("**identical** (apart from timings)" if same else f"**differ** in {len(diff)} rows, e.g. {diff[:3]}")
            + f"; wall {walls[(what, False)]:.0f} s -> {walls[(what, True)]:.0f} s "
            f"({walls[(what, False)] / walls[(what, True)]:.2f}x)"
        )
    text = "\n".join(verdict)
    print(text)
    stamp = datetime.datetime.now().strftime("%Y-%m-%d %H:%M")
    args.results.parent.mkdir(parents=True, exist_ok=True)
    with args.results.open("a") as f:
        f.write(f"\n## {stamp}: `python {' '.join(sys.argv)}`\n\n{text}\n")
    sys.exit(0 if all("identical" in v for v in verdict) else 1)


if __name__ == "__main__":
    main()
