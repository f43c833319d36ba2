"""One ``b2ff leaderboard`` run from a benchmark script (resumable: the same command finishes a killed run).

from _board_run import run_board   # in a script run as ``python benchmarks/<script>.py``
run_board(["--split", "test", "--n", "24", "--rules", "no-fix"], out, workers=2)
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path


def run_board(flags: list[str], out: Path, *, workers: int = 2, calibration: str | None = None) -> None:
    """``b2ff leaderboard <flags> --qualitative 0 --workers W --out OUT`` (+ the trigger calibration), printed first."""
    cmd = [sys.executable, "-m", "b2ff_policy.cli", "leaderboard", *flags, "--qualitative", "0"]
    cmd += ["--workers", str(workers), "--out", str(out)]
    if calibration:
        cmd += ["--trigger-calibration", calibration]
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)
