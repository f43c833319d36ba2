"""Rendering and torch training in one process, with PyPI's CUDA torch build.

    # a venv that ignores the local CPU wheel, as a new user's machine would have (about 7 GB):
    env -u PIP_FIND_LINKS PIP_CONFIG_FILE=/dev/null python3 -m venv /tmp/venv_cuda
    env -u PIP_FIND_LINKS PIP_CONFIG_FILE=/dev/null /tmp/venv_cuda/bin/pip install torch==2.13.0
    env -u PIP_FIND_LINKS PIP_CONFIG_FILE=/dev/null /tmp/venv_cuda/bin/pip install -e ".[test,policy,ray]"
    /tmp/venv_cuda/bin/python benchmarks/two_llvms.py [--pytest]

Each case runs in a fresh subprocess and reports its exit status:
  1. ``mesa-then-triton``: ``import mujoco`` with ``MUJOCO_GL=egl`` (which loads Mesa's LLVM), then
     ``import triton``: the cause, without b2ff. It segfaults (rc -11) where triton is installed.
  2. ``b2ff-render-then-train``: ``import b2ff_gym``, render a real LIBERO frame, then ``torch._dynamo``
     and an AdamW step (what ``b2ff train-policy`` does). Must exit 0: ``b2ff_gym._llvm`` loads triton first.
  3. ``b2ff-no-preload``: case 2 with ``B2FF_PRELOAD_TRITON=0``: segfaults again (the fix is what helps).
  4. with ``--pytest``: the README's test command, ``pytest -m "not slow or ci_slow"``, in this venv.
Prints and appends a table to ``benchmarks/results/two_llvms.md``. Without triton (the local CPU
wheel) cases 1-3 have nothing to show; the script says so.
"""

from __future__ import annotations

import argparse
import datetime
import importlib.util
import os
import subprocess
import sys
import time
from pathlib import Path

CASES = {
    "mesa-then-triton": ("import mujoco, triton", {"MUJOCO_GL": "egl"}, "crash"),
    "b2ff-render-then-train": (
        "import b2ff_gym.env as e\n"
        "env = e.B2FFLiberoEnv('Object', obs_mode='rgb', task_id=0, camera_height=64, camera_width=64)\n"
        "obs, _ = env.reset(seed=0, options={'init_state_id': 0}); assert obs['agentview_image'].any()\n"
        "import torch, torch._dynamo\n"
        "net = torch.nn.Linear(4, 2); opt = torch.optim.AdamW(net.parameters())\n"
        "net(torch.ones(3, 4)).sum().backward(); opt.step(); env.close(); print('ok')",
        {},
        "ok",
    ),
}
CASES["b2ff-no-preload"] = (CASES["b2ff-render-then-train"][0], {"B2FF_PRELOAD_TRITON": "0"}, "crash")


def _run(code: str, extra: dict[str, str]) -> tuple[int, float]:
    t = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", code], env={**os.environ, **extra}, capture_output=True, text=True)
    return r.returncode, time.perf_counter() - t


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--pytest", action="store_true", help="also run the README's test command in this venv")
    args = p.parse_args()
    import torch

    has_triton = importlib.util.find_spec("triton") is not None
    lines = [f"- python `{sys.executable}`, torch {torch.__version__}, triton installed: {has_triton}", ""]
    lines += ["| case | expected | exit status | seconds | verdict |", "|---|---|---|---|---|"]
    ok = True
    for name, (code, extra, want) in CASES.items():
        if not has_triton and name == "mesa-then-triton":
            lines.append(f"| {name} | n/a: no triton to import | | | skipped |")
            continue
        rc, sec = _run(code, extra)
        if not has_triton:
            good, want = rc == 0, "ok (no triton)"
        else:
            good = (rc == 0) if want == "ok" else (rc != 0)
        ok &= good or name == "b2ff-no-preload"  # the no-preload case only shows the fix matters
        lines.append(f"| {name} | {want} | {rc} | {sec:.1f} | {'as expected' if good else '**unexpected**'} |")
    if args.pytest:
        t = time.perf_counter()
        cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-m", "not slow or ci_slow"]
        r = subprocess.run(cmd, capture_output=True, text=True)
        tail = (r.stdout.strip().splitlines() or ["(no output)"])[-1]
        ok &= r.returncode == 0
        lines += [
            "",
            f'- `pytest -m "not slow or ci_slow"`: exit {r.returncode} in {time.perf_counter() - t:.0f} s: {tail}',
        ]
    text = "\n".join(lines)
    print(text)
    out = Path("benchmarks/results/two_llvms.md")
    out.parent.mkdir(parents=True, exist_ok=True)
    stamp = datetime.datetime.now().strftime("%Y-%m-%d %H:%M")
    with out.open("a") as f:
        f.write(f"\n## {stamp}: `python {' '.join(sys.argv)}`\n\n{text}\n")
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
