"""Same seeds, same rows: a fixed quick leaderboard recorded once, compared after a change (issue 17).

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

RESULTS = Path("benchmarks/results")
BASELINE = RESULTS / "board_regression_baseline.jsonl"
# identity of the policy (a path before issue 17, a spec after) and how it was fingerprinted
_IGNORED = ("policy", "policy_sha", "policy_fingerprint")
_BOOKKEEPING = ("reused", "new_sim_steps")


def _strip(row: dict) -> dict:
    return {k: v for k, v in row.items() if not k.endswith("seconds") and k not in _IGNORED}


def _key(row: dict) -> tuple:
    return (row["instance"], row["rule"], row["seed"])


def _board(out: Path, n: int, workers: int, code: Path | None) -> tuple[list[dict], list[str]]:
    shutil.rmtree(out, ignore_errors=True)
    cmd = [str(Path(sys.executable).with_name("b2ff")), "leaderboard", "--n", str(n), "--qualitative", "0"]
    cmd += ["--workers", str(workers), "--out", str(out)]
    env = dict(os.environ)
    if code is not None:
        env["PYTHONPATH"] = os.pathsep.join([str(code.resolve()), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL, cwd=code or Path.cwd())
    rows = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines() if x.strip()]
    return rows, cmd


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
    rows, cmd = _board(args.out / "baseline", args.n, args.workers, args.code)
    head = {"_meta": {"command": " ".join(cmd[1:]), "commit": _commit(args.code or Path.cwd()), "n": args.n}}
    with BASELINE.open("w") as f:
        f.write(json.dumps(head) + "\n")
        for r in sorted(rows, key=lambda r: (r["suite"], *_key(r))):
            f.write(json.dumps(_strip(r), sort_keys=True) + "\n")
    text = f"- recorded {len(rows)} rows at {head['_meta']['commit']} into `{BASELINE}`"
    print(text)
    _append(text, sys.argv)
    return 0


def compare(args: argparse.Namespace) -> int:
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
    sub.choices["record"].add_argument("--n", type=int, default=6, help="test instances per suite")
    sub.choices["compare"].add_argument("--expect-changed", nargs="*", default=[], help="rules allowed to differ")
    sub.choices["compare"].add_argument("--no-run", action="store_true", help="compare the last run's rows")
    args = p.parse_args()
    sys.exit(record(args) if args.cmd == "record" else compare(args))


if __name__ == "__main__":
    main()
