"""End to end, side by side on this machine: the quick board and a label sample, today's step against split.

    python benchmarks/board_speed.py [--workers 2] [--draws 2] [--label-n 2] [--out runs/bench/board_speed] [--publish]
    python benchmarks/board_speed.py --no-run --out runs/bench/board_speed --publish   # re-read the last runs

Three arms, one after the other, each from a cold recovery-entry cache (its own directory), on the same
instances and rules:

* ``exact-compile``: physics ``exact`` with every task model compiled from XML (``B2FF_MODEL_CACHE=off``):
  the project before the model cache, the baseline the targets are set against;
* ``exact``: physics ``exact`` with the compiled-model cache (:mod:`b2ff_gym.model_cache`) warm;
* ``split``: physics ``split``, the model cache warm.

The warm cache is ``<out>/models``, filled before the timed runs by building every task of the four suites
once (the one-time cost on a machine, reported apart). Per arm:

* **board**: ``b2ff leaderboard --n 3`` (the quick board: 12 ``test`` instances over the four suites, every
  rule and the oracle) with ``--draws`` noise draws, no videos;
* **labels**: ``b2ff collect-labels --n LABEL_N --draws 4`` (``train``: no-fix and the oracle in every draw).

Reported: wall seconds, episode-seconds (the rows' own time: what the workers spent) and, for labels,
instance-draws per hour; then a projection, from the board's per-instance costs by suite, of the full
``test`` board over K = 3 draws (every rule on every recoverable instance; the oracle on a stratified
third). The two exact arms' rows must be equal but for their timings (the cache loads the same model).
Writes ``<out>/<arm>/{board,labels}`` and ``<out>/speed.json``; ``--publish`` appends the tables to
``benchmarks/results/board_speed.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

from _publish import show

from b2ff_policy.runs import row_differences, row_key

# arm -> (physics, compiled-model cache)
ARMS = {"exact-compile": ("exact", False), "exact": ("exact", True), "split": ("split", True)}
PROJECT_K = 3
SUITES = ("Object", "Spatial", "Goal", "Long")


def _b2ff(args: list[str], env: dict[str, str]) -> float:
    t = time.perf_counter()
    subprocess.run([str(Path(sys.executable).with_name("b2ff")), *args], check=True, stdout=subprocess.DEVNULL, env=env)
    return time.perf_counter() - t


def _cache_env(out: Path, warm: bool) -> dict[str, str]:
    env = dict(os.environ)
    env["B2FF_MODEL_CACHE"] = str(out / "models") if warm else "off"
    env["B2FF_MODEL_CACHE_GB"] = "64"  # every task stays: the arms must not evict each other's models
    return env


def warm_models(out: Path) -> dict[str, float]:
    """Build every task of the four suites once into ``<out>/models``: seconds and bytes of the one-time fill."""
    code = (
        "import time; from b2ff_gym import _libero; from b2ff_gym.suites import get_suite, num_tasks\n"
        "t = time.perf_counter()\n"
        f"for s in {SUITES!r}:\n"
        "    name = get_suite(s).libero_name\n"
        "    for k in range(num_tasks(s)):\n"
        "        _libero.make_raw_env(_libero.task_info(name, k)['bddl_file'], render=False).close()\n"
        "print(time.perf_counter() - t)"
    )
    r = subprocess.run(
        [sys.executable, "-c", code], check=True, capture_output=True, text=True, env=_cache_env(out, True)
    )
    files = list((out / "models").glob("*.mjb"))
    return {"fill_s": float(r.stdout.split()[-1]), "models": len(files), "bytes": sum(f.stat().st_size for f in files)}


def _rows(run: Path) -> list[dict]:
    return [json.loads(x) for x in (run / "episodes.jsonl").read_text().splitlines() if x.strip()]


def run(args: argparse.Namespace) -> dict:
    walls: dict[str, dict[str, float]] = {"models": warm_models(args.out)}
    for arm, (mode, cached) in ARMS.items():
        d = args.out / arm
        shutil.rmtree(d, ignore_errors=True)  # a fresh run (a leaderboard would resume)
        env = _cache_env(args.out, cached)
        common = ["--physics", mode, "--workers", str(args.workers)]
        board = ["leaderboard", "--n", "3", "--qualitative", "0", "--draws", str(args.draws), *common]
        board += ["--out", str(d / "board"), "--entry-cache", str(d / "board_entries")]
        labels = ["collect-labels", "--n", str(args.label_n), "--draws", "4", *common]
        labels += ["--out", str(d / "labels"), "--entry-cache", str(d / "label_entries")]
        walls[arm] = {"board": _b2ff(board, env), "labels": _b2ff(labels, env)}
    (args.out / "walls.json").write_text(json.dumps(walls, indent=1))
    return walls


def _costs(rows: list[dict]) -> dict[str, dict[str, float]]:
    """Per suite: mean seconds per instance of draw 0 and of a later draw, for the oracle and the rest."""
    per: dict[tuple, float] = defaultdict(float)
    for r in rows:
        part = "oracle" if r["rule"] == "oracle" else "rules"
        per[(r["suite"], r["instance"], part, "d0" if r["draw"] == 0 else "dj", r["draw"])] += r["seconds"]
    out: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    for (suite, _, part, which, _), s in per.items():
        out[suite][f"{part}_{which}"].append(s)
    return {s: {k: sum(v) / len(v) for k, v in d.items()} for s, d in out.items()}


def _projection(rows: list[dict]) -> tuple[float, dict[str, float]]:
    """Episode-seconds of the full test board over PROJECT_K draws, from this board's per-instance costs."""
    from b2ff_gym.instances import load_instances

    total, by = 0.0, {}
    for suite, c in _costs(rows).items():
        n = sum(1 for i in load_instances(suite, "test") if i.get("recoverable", True))
        later = PROJECT_K - 1
        rules = c.get("rules_d0", 0.0) + later * c.get("rules_dj", c.get("rules_d0", 0.0))
        oracle = c.get("oracle_d0", 0.0) + later * c.get("oracle_dj", c.get("oracle_d0", 0.0))
        by[suite] = n * rules + n / 3 * oracle
        total += by[suite]
    return total, by


def report(args: argparse.Namespace, walls: dict) -> str:
    res: dict[str, dict] = {}
    for arm in ARMS:
        b, lab = _rows(args.out / arm / "board"), _rows(args.out / arm / "labels")
        pairs = len({(r["instance"], r["draw"]) for r in lab})
        proj, _ = _projection(b)
        res[arm] = {
            "board_wall": walls.get(arm, {}).get("board"),
            "board_episode_s": sum(r["seconds"] for r in b),
            "board_rows": len(b),
            "labels_wall": walls.get(arm, {}).get("labels"),
            "labels_episode_s": sum(r["seconds"] for r in lab),
            "label_pairs": pairs,
            "projection_s": proj,
            "rows": {row_key(r): r for r in b + lab},
        }
    base, e, s = res["exact-compile"], res["exact"], res["split"]
    equal_cache = row_differences(base["rows"], e["rows"])
    same = sum(e["rows"][k]["success"] == s["rows"].get(k, {}).get("success") for k in e["rows"])

    def h(x: float | None) -> str:
        return "-" if x is None else f"{x:.0f}"

    def ratio(a: float | None, b: float | None) -> str:
        return f"{a / b:.2f}" if a and b else "-"

    def line(name: str, key: str, fmt=h, scale: float = 1.0) -> str:
        v = [res[a][key] for a in ARMS]
        v = [None if x is None else x * scale for x in v]
        return (
            f"| {name} | {' | '.join(fmt(x) for x in v)} | {ratio(v[2], v[0])} | {ratio(v[2], v[1])} | "
            f"{ratio(v[1], v[0])} |"
        )

    def per_hour(r: dict) -> float:
        return 3600 * r["label_pairs"] / r["labels_episode_s"]

    m = walls.get("models", {})
    lines = [
        f"The quick board (`b2ff leaderboard --n 3 --draws {args.draws}`: 12 test instances, every rule and the "
        f"oracle) and a label sample (`b2ff collect-labels --n {args.label_n} --draws 4`), each arm from a cold "
        f"recovery-entry cache, {args.workers} workers, one after the other on this machine. `exact-compile`: "
        "today's exact step compiling every model (`B2FF_MODEL_CACHE=off`); `exact` and `split`: the "
        "compiled-model cache warm"
        + (
            f" (filled once before: {m['models']} task models, {m['bytes'] / 2**30:.1f} GiB, {m['fill_s']:.0f} s)."
            if m
            else "."
        ),
        "",
        "| | exact-compile | exact | split | split / exact-compile | split / exact | exact / exact-compile |",
        "|---|---|---|---|---|---|---|",
        line("board wall s", "board_wall"),
        line("board episode-seconds", "board_episode_s"),
        line(f"labels wall s ({e['label_pairs']} instance-draws)", "labels_wall"),
        "| label instance-draws per hour (episode time, 1 worker) | "
        + " | ".join(f"{per_hour(res[a]):.0f}" for a in ARMS)
        + f" | {per_hour(s) / per_hour(base):.2f}x | {per_hour(s) / per_hour(e):.2f}x | "
        f"{per_hour(e) / per_hour(base):.2f}x |",
        line(
            f"projected full test board, K = {PROJECT_K}, oracle on a third: episode-hours",
            "projection_s",
            lambda x: f"{x:.1f}",
            1 / 3600,
        ),  # fmt: skip
        line(
            f"the same on {args.workers} workers: wall hours",
            "projection_s",
            lambda x: f"{x:.1f}",
            1 / 3600 / args.workers,
        ),  # fmt: skip
        "",
        "Rows with and without the model cache (exact-compile against exact, board and labels, timings aside): "
        + ("all equal." if not equal_cache else f"{len(equal_cache)} differ: " + "; ".join(equal_cache[:5])),
        f"Board and label outcomes equal between exact and split on {same} of {len(e['rows'])} (instance, rule, "
        "draw) rows (split is not bitwise exact: a differing outcome is the chaos of contact, judged over draws "
        "by `benchmarks/split_validation.py`).",
    ]
    (args.out / "speed.json").write_text(
        json.dumps({a: {k: v for k, v in r.items() if k != "rows"} for a, r in res.items()} | {"models": m}, indent=1)
    )
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--draws", type=int, default=2)
    p.add_argument("--label-n", type=int, default=2, help="train instances per suite for the label sample")
    p.add_argument("--out", type=Path, default=Path("runs/bench/board_speed"))
    p.add_argument("--no-run", action="store_true")
    p.add_argument("--publish", action="store_true")
    args = p.parse_args()
    walls = {} if args.no_run else run(args)
    if args.no_run and (args.out / "walls.json").exists():
        walls = json.loads((args.out / "walls.json").read_text())
    show("board_speed", report(args, walls), args.publish)


if __name__ == "__main__":
    main()
