"""End to end, side by side on this machine: the quick board and a label sample under physics exact and split.

    python benchmarks/board_speed.py [--workers 2] [--draws 2] [--label-n 2] [--out runs/bench/board_speed] [--publish]
    python benchmarks/board_speed.py --no-run --out runs/bench/board_speed --publish   # re-read the last runs

Per mode, one after the other, each from a cold recovery-entry cache (its own directory) and the same
instances and rules:

* **board**: ``b2ff leaderboard --n 3`` (the quick board: 12 ``test`` instances over the four suites, every
  rule and the oracle) with ``--draws`` noise draws, no videos;
* **labels**: ``b2ff collect-labels --n LABEL_N --draws 4`` (``train``: no-fix and the oracle in every draw).

Reported: wall seconds, episode-seconds (the rows' own time: what the workers spent) and, for labels,
instance-draws per hour; then a projection, from the board's per-instance costs by suite, of the full
``test`` board over K = 3 draws (every rule on every recoverable instance; the oracle on a stratified
third), in both modes. Writes ``<out>/<mode>/{board,labels}`` and ``<out>/speed.json``; ``--publish``
appends the tables to ``benchmarks/results/board_speed.md``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

from _publish import show

MODES = ("exact", "split")
PROJECT_K = 3


def _b2ff(args: list[str]) -> float:
    t = time.perf_counter()
    subprocess.run([str(Path(sys.executable).with_name("b2ff")), *args], check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t


def _rows(run: Path) -> list[dict]:
    return [json.loads(x) for x in (run / "episodes.jsonl").read_text().splitlines() if x.strip()]


def run(args: argparse.Namespace) -> dict:
    walls: dict[str, dict[str, float]] = {}
    for mode in MODES:
        d = args.out / mode
        shutil.rmtree(d, ignore_errors=True)  # a fresh run (a leaderboard would resume)
        common = ["--physics", mode, "--workers", str(args.workers)]
        board = ["leaderboard", "--n", "3", "--qualitative", "0", "--draws", str(args.draws), *common]
        board += ["--out", str(d / "board"), "--entry-cache", str(d / "board_entries")]
        labels = ["collect-labels", "--n", str(args.label_n), "--draws", "4", *common]
        labels += ["--out", str(d / "labels"), "--entry-cache", str(d / "label_entries")]
        walls[mode] = {"board": _b2ff(board), "labels": _b2ff(labels)}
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
    for mode in MODES:
        b, lab = _rows(args.out / mode / "board"), _rows(args.out / mode / "labels")
        pairs = len({(r["instance"], r["draw"]) for r in lab})
        proj, by = _projection(b)
        res[mode] = {
            "board_wall": walls.get(mode, {}).get("board"),
            "board_episode_s": sum(r["seconds"] for r in b),
            "board_rows": len(b),
            "labels_wall": walls.get(mode, {}).get("labels"),
            "labels_episode_s": sum(r["seconds"] for r in lab),
            "label_pairs": pairs,
            "projection_s": proj,
            "projection_by_suite": by,
            "success": {(r["instance"], r["rule"], r["draw"]): r["success"] for r in b},
        }
    e, s = res["exact"], res["split"]
    same = sum(e["success"][k] == s["success"].get(k) for k in e["success"])

    def h(x: float | None) -> str:
        return "-" if x is None else f"{x:.0f}"

    lines = [
        f"The quick board (`b2ff leaderboard --n 3 --draws {args.draws}`: 12 test instances, every rule and the "
        f"oracle) and a label sample (`b2ff collect-labels --n {args.label_n} --draws 4`), each mode from a cold "
        f"recovery-entry cache, {args.workers} workers, one after the other on this machine.",
        "",
        "| | exact | split | split / exact |",
        "|---|---|---|---|",
        f"| board wall s | {h(e['board_wall'])} | {h(s['board_wall'])} | "
        + (f"{s['board_wall'] / e['board_wall']:.2f} |" if e["board_wall"] and s["board_wall"] else "- |"),
        f"| board episode-seconds | {e['board_episode_s']:.0f} | {s['board_episode_s']:.0f} | "
        f"{s['board_episode_s'] / e['board_episode_s']:.2f} |",
        f"| labels wall s ({e['label_pairs']} instance-draws) | {h(e['labels_wall'])} | {h(s['labels_wall'])} | "
        + (f"{s['labels_wall'] / e['labels_wall']:.2f} |" if e["labels_wall"] and s["labels_wall"] else "- |"),
        f"| label instance-draws per hour (episode time, 1 worker) | "
        f"{3600 * e['label_pairs'] / e['labels_episode_s']:.0f} | "
        f"{3600 * s['label_pairs'] / s['labels_episode_s']:.0f} | "
        f"{e['labels_episode_s'] / s['labels_episode_s']:.2f}x |",
        f"| projected full test board, K = {PROJECT_K}, oracle on a third: episode-hours | "
        f"{e['projection_s'] / 3600:.1f} | {s['projection_s'] / 3600:.1f} | "
        f"{s['projection_s'] / e['projection_s']:.2f} |",
        f"| the same on {args.workers} workers: wall hours | {e['projection_s'] / 3600 / args.workers:.1f} | "
        f"{s['projection_s'] / 3600 / args.workers:.1f} | |",
        "",
        f"Board outcomes equal between the modes on {same} of {len(e['success'])} (instance, rule, draw) rows "
        "(split is not bitwise exact: a differing outcome is the chaos of contact, judged over draws by "
        "`benchmarks/split_validation.py`).",
    ]
    (args.out / "speed.json").write_text(
        json.dumps({m: {k: v for k, v in r.items() if k != "success"} for m, r in res.items()}, indent=1)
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
