"""Same seeds, same rows: a fixed quick leaderboard (and a fixed sample of the other pipelines) recorded
once, compared after a change.

    # before a change (or on a checkout of the old code: --code DIR puts DIR first on PYTHONPATH)
    .venv/bin/python benchmarks/board_regression.py record [--code /tmp/base] [--n 6]
    # after it
    .venv/bin/python benchmarks/board_regression.py compare [--expect-changed random jittered-nominal]

``record`` runs ``b2ff leaderboard --n N --qualitative 0`` (every registered rule and the oracle, N test
instances per suite with a shipped checkpoint) and keeps its rows, less timings, in
``benchmarks/results/board_regression_baseline.jsonl`` with the command and commit that made them.
``compare`` runs the same board with the current code and compares row by row on the keys the
baseline has (timings and the policy's identity, which a refactor may rename, left out). Rules named
in ``--expect-changed`` may differ (a defect fix that is meant to change them); every other row must be
equal in its outcome. Two keys are bookkeeping of shared-prefix branching, not outcomes: which rule's
row first ran a shared candidate branch (``reused``) and so counts its steps (``new_sim_steps``); when
an expected change moves a rule onto another candidate, other rules' bookkeeping moves with it, and
such rows are counted apart (``bookkeeping only``). ``--no-run`` compares the rows of the last run.
Besides the board, ``record`` / ``compare`` cover the other loops and pools that a refactor may touch
(``--parts``, default all): ``nominal`` (``benchmarks/policy_success.py`` on tasks 0 and 3 of every
suite, 2 init states each: success, steps, error per episode), ``demos`` (``b2ff collect-demos`` of 2
Goal task-0 demos with DART noise 0 and 0.05: every dataset's bytes and every attribute, hashed) and
``takeovers`` (``b2ff collect-takeovers`` of 2 Goal task-0 rollouts, 1 takeover each, successes
included: hashed the same way). Their baseline is ``benchmarks/results/pipeline_regression_baseline.json``.

Prints and appends the verdict to ``benchmarks/results/board_regression.md``; exits 1 when a row that
should be equal differs or is missing.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import shutil
import subprocess
import sys
from collections import Counter
from pathlib import Path
from typing import Any

RESULTS = Path("benchmarks/results")
BASELINE = RESULTS / "board_regression_baseline.jsonl"
PIPELINES = RESULTS / "pipeline_regression_baseline.json"
PARTS = ("board", "nominal", "demos", "takeovers")
# the policy's identity (its label and fingerprint): a refactor may rename it without changing an outcome
_IGNORED = ("policy", "policy_sha", "policy_fingerprint")
_BOOKKEEPING = ("reused", "new_sim_steps")


def _strip(row: dict) -> dict:
    return {k: v for k, v in row.items() if not k.endswith("seconds") and k not in _IGNORED}


def _key(row: dict) -> tuple:
    return (row["instance"], row["rule"], row["seed"])


def _run(cmd: list[str], code: Path | None) -> None:
    env = dict(os.environ)
    if code is not None:
        env["PYTHONPATH"] = os.pathsep.join([str(code.resolve()), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL, cwd=code or Path.cwd())


def _rows(path: Path) -> list[dict]:
    return [json.loads(x) for x in path.read_text().splitlines() if x.strip()]


def _board(out: Path, n: int, workers: int, code: Path | None) -> tuple[list[dict], list[str]]:
    shutil.rmtree(out, ignore_errors=True)
    cmd = [str(Path(sys.executable).with_name("b2ff")), "leaderboard", "--n", str(n), "--qualitative", "0"]
    cmd += ["--workers", str(workers), "--out", str(out)]
    if code is None:  # a cold recovery-entry cache (older code has none)
        cmd += ["--entry-cache", str(out / "entry_cache")]
    _run(cmd, code)
    return _rows(out / "episodes.jsonl"), cmd


def _h5_digest(path: Path) -> dict[str, str]:
    """One SHA-256 per demo group (``data/<key>``, or a top-level group): its datasets' names, dtypes,
    shapes and bytes, and its attributes (timings and checkpoint paths left out; the fingerprint stays),
    so a reordered write gives the same digests; the file's own attributes under ``<file>``."""
    import hashlib

    import h5py
    import numpy as np

    def add(h: Any, obj: Any) -> None:
        for k in sorted(obj.attrs):
            if "second" not in k and "time" not in k and k != "checkpoint":  # a path: where the code is
                h.update(f"{obj.name}@{k}={np.asarray(obj.attrs[k]).tolist()!r}".encode())

    def digest(obj: Any) -> str:
        h = hashlib.sha256()
        add(h, obj)
        items = [(obj.name, obj)] if isinstance(obj, h5py.Dataset) else []
        if isinstance(obj, h5py.Group):
            obj.visititems(lambda key, o: items.append((key, o)))
        for key, o in items:
            add(h, o)
            if isinstance(o, h5py.Dataset):
                a = o[()]
                h.update(f"{key}:{getattr(a, 'dtype', type(a))}:{np.shape(a)}".encode())
                h.update(np.ascontiguousarray(a).tobytes() if isinstance(a, np.ndarray) else repr(a).encode())
        return h.hexdigest()[:16]

    with h5py.File(path, "r") as f:
        nested = isinstance(f.get("data"), h5py.Group)
        out = {name: digest(f[name]) for name in sorted(f"data/{k}" for k in f["data"]) if nested}
        out |= {name: digest(f[name]) for name in sorted(f) if not nested}
        h = hashlib.sha256()
        add(h, f)
        if nested:
            add(h, f["data"])
        out["<file>"] = h.hexdigest()[:16]
    return out


def _pipelines(out: Path, parts: tuple[str, ...], workers: int, code: Path | None) -> dict[str, dict]:
    """The non-board parts: per part, a dict of comparable records (episode outcomes or HDF5 digests)."""
    b2ff, py = str(Path(sys.executable).with_name("b2ff")), sys.executable
    res: dict[str, dict] = {}
    w = ["--workers", str(workers)]
    if "nominal" in parts:
        shutil.rmtree(out / "nominal", ignore_errors=True)
        args = ["--tasks", "0", "3", "--n-init", "2", *w, "--out", str(out / "nominal/rows.jsonl")]
        _run([py, "benchmarks/policy_success.py", *args, "--table", str(out / "nominal.md")], code)
        res["nominal"] = {
            f"{r['suite']}/{r['task_id']}/{r['init_state_id']}": {k: r[k] for k in ("success", "steps", "error")}
            for r in _rows(out / "nominal/rows.jsonl")
        }
    if "demos" in parts:
        shutil.rmtree(out / "demos", ignore_errors=True)
        args = ["--suites", "Goal", "--tasks", "0", "--n-demos", "2", "--noise-levels", "0.0", "0.05"]
        args += ["--placements", "init-states"]  # the baseline's mode (the default became sampled)
        _run([b2ff, "collect-demos", *args, *w, "--out", str(out / "demos")], code)
        res["demos"] = _h5_digest(out / "demos/Goal.hdf5")
    if "takeovers" in parts:
        shutil.rmtree(out / "takeovers", ignore_errors=True)
        args = ["--suite", "Goal", "--tasks", "0", "--rollouts", "2", "--takeovers", "1", "--from-successes"]
        _run([b2ff, "collect-takeovers", *args, *w, "--out", str(out / "takeovers")], code)
        res["takeovers"] = _h5_digest(out / "takeovers/Goal.hdf5")
    return res


def _commit(where: Path) -> str:
    r = subprocess.run(["git", "-C", str(where), "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    dirty = subprocess.run(
        ["git", "-C", str(where), "status", "--porcelain", "--untracked-files=no"], capture_output=True
    )
    return r.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")


def _append(text: str, argv: list[str]) -> None:
    stamp = datetime.datetime.now().strftime("%Y-%m-%d %H:%M")
    RESULTS.mkdir(parents=True, exist_ok=True)
    with (RESULTS / "board_regression.md").open("a") as f:
        f.write(f"\n## {stamp}: `python {' '.join(argv)}`\n\n{text}\n")


def record(args: argparse.Namespace) -> int:
    texts = []
    other = _pipelines(args.out / "baseline_pipelines", args.parts, args.workers, args.code)
    if other:
        old = json.loads(PIPELINES.read_text()) if PIPELINES.exists() else {}
        parts = sorted({*old.get("_meta", {}).get("parts", ()), *other})
        meta = {"commit": _commit(args.code or Path.cwd()), "parts": parts}
        PIPELINES.write_text(json.dumps({**old, **other, "_meta": meta}, indent=1, sort_keys=True) + "\n")
        texts.append(f"- recorded {', '.join(f'{k}: {len(v)}' for k, v in other.items())} at {meta['commit']}")
    if "board" not in args.parts:
        _append("\n".join(texts), sys.argv)
        return 0
    rows, cmd = _board(args.out / "baseline", args.n, args.workers, args.code)
    shown = [os.path.relpath(c) if os.path.isabs(c) else c for c in cmd[1:]]  # no machine paths in the file
    head = {"_meta": {"command": " ".join(shown), "commit": _commit(args.code or Path.cwd()), "n": args.n}}
    with BASELINE.open("w") as f:
        f.write(json.dumps(head) + "\n")
        for r in sorted(rows, key=lambda r: (r["suite"], *_key(r))):
            f.write(json.dumps(_strip(r), sort_keys=True) + "\n")
    texts.append(f"- recorded {len(rows)} rows at {head['_meta']['commit']} into `{BASELINE}`")
    print("\n".join(texts))
    _append("\n".join(texts), sys.argv)
    return 0


def _compare_pipelines(args: argparse.Namespace) -> tuple[list[str], int]:
    """Each non-board part's records against the baseline: equal, changed, missing, new."""
    parts = tuple(p for p in args.parts if p != "board")
    if not parts:
        return [], 0
    base = json.loads(PIPELINES.read_text())
    now = _pipelines(args.out / "current_pipelines", parts, args.workers, args.code)
    out = ["", "| part | records | equal | changed | missing | new |", "|---|---|---|---|---|---|"]
    bad = 0
    for p in parts:
        b, c = base.get(p, {}), now[p]
        eq = sum(c.get(k) == v for k, v in b.items())
        ch = sum(k in c and c[k] != v for k, v in b.items())
        miss, new = sum(k not in c for k in b), sum(k not in b for k in c)
        bad += ch + miss + new + (not b)
        out.append(f"| {p} | {len(b)} | {eq} | {ch} | {miss} | {new} |")
    return out, bad


def compare(args: argparse.Namespace) -> int:
    extra, extra_bad = _compare_pipelines(args)
    if "board" not in args.parts:
        text = "\n".join([*extra, "", "**verdict: " + ("all equal**" if not extra_bad else "differences**")])
        print(text)
        _append(text, sys.argv)
        return 1 if extra_bad else 0
    lines = [json.loads(x) for x in BASELINE.read_text().splitlines() if x.strip()]
    meta, base = lines[0]["_meta"], {_key(r): r for r in lines[1:]}
    cur_dir = args.out / "current"
    if args.no_run:  # the rows and the commit of the last run
        rows = [json.loads(x) for x in (cur_dir / "episodes.jsonl").read_text().splitlines() if x.strip()]
        commit = (cur_dir / "commit.txt").read_text().strip() if (cur_dir / "commit.txt").exists() else "?"
    else:
        commit = _commit(args.code or Path.cwd())
        rows, _ = _board(cur_dir, meta["n"], args.workers, args.code)
        (cur_dir / "commit.txt").write_text(commit + "\n")
    now = {_key(r): _strip(r) for r in rows}
    same, changed, missing, books = Counter(), Counter(), Counter(), Counter()
    examples: list[str] = []
    for k, b in base.items():
        rule = k[1]
        if k not in now:
            missing[rule] += 1
            continue
        cur = now[k]
        diff = sorted(f for f in b if cur.get(f) != b[f])
        if diff and set(diff) <= set(_BOOKKEEPING) and rule not in args.expect_changed:
            books[rule] += 1
        elif diff:
            changed[rule] += 1
            if rule not in args.expect_changed and len(examples) < 5:
                examples.append(f"{k}: {', '.join(diff)}")
        else:
            same[rule] += 1
    bad = sum(v for r, v in changed.items() if r not in args.expect_changed) + sum(missing.values())
    rules = list(dict.fromkeys(k[1] for k in base))
    out = [
        f"- baseline: {len(base)} rows of `{meta['command']}` at {meta['commit']}; now at {commit}",
        "",
        "| rule | equal | bookkeeping only | changed | missing | change expected |",
        "|---|---|---|---|---|---|",
    ]
    out += [
        f"| {r} | {same[r]} | {books[r]} | {changed[r]} | {missing[r]} | {'yes' if r in args.expect_changed else 'no'} |"  # noqa: E501
        for r in rules
    ]
    out += extra
    bad += extra_bad
    out += ["", "**verdict: " + ("every row that should be equal is equal**" if not bad else f"{bad} rows differ**")]
    out += [f"  - {e}" for e in examples]
    text = "\n".join(out)
    print(text)
    _append(text, sys.argv)
    return 1 if bad else 0


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    for name in ("record", "compare"):
        s = sub.add_parser(name)
        s.add_argument("--code", type=Path, default=None, help="a checkout whose code runs (default: this one)")
        s.add_argument("--workers", type=int, default=2)
        s.add_argument("--out", type=Path, default=Path("runs/bench/board_regression").resolve())
        s.add_argument("--parts", nargs="*", default=list(PARTS), choices=PARTS, help="what to record/compare")
    sub.choices["record"].add_argument("--n", type=int, default=6, help="test instances per suite")
    sub.choices["compare"].add_argument("--expect-changed", nargs="*", default=[], help="rules allowed to differ")
    sub.choices["compare"].add_argument("--no-run", action="store_true", help="compare the last run's rows")
    args = p.parse_args()
    sys.exit(record(args) if args.cmd == "record" else compare(args))


if __name__ == "__main__":
    main()
