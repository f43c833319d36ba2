"""``--trace``: one JSONL line per decision point of every row, and ``b2ff trace-summary`` to read it.

    b2ff leaderboard --trace --n 3 --suites Goal       # runs/leaderboard/trace.jsonl
    b2ff trace-summary --path runs/leaderboard/trace.jsonl   # per rule: chunks, modes, milestones, latency

A line is one decision point of one row: the row's identity (policy, instance, rule, seed, draw), the
chunk index ``t`` (1-based), the ``mode`` that produced the chunk (``joint`` or ``action-only``), the bank
index of the milestone it was conditioned on (action-only chunks), the policy call's latency in seconds
(for a remote policy: the round trips too) and the policy's chunk (``action``, L x 7, before a draw's
action noise). A row's trace is its whole episode: a branch's lines repeat the shared prefix's. Lines
are appended as rows finish, so a resumed run appends the rows it reruns (the last line of a key wins
in the summary).
"""

from __future__ import annotations

import dataclasses
import json
import statistics
from collections import defaultdict
from pathlib import Path
from typing import Any

TRACE_FILE = "trace.jsonl"
TRACE_SCHEMA = "b2ff-trace/1"
_KEY = ("policy", "instance", "rule", "seed", "draw")


def write_trace(path: Path, rows: list[dict[str, Any]]) -> int:
    """Pop each row's ``_trace`` and append its lines to ``path``; returns the lines written."""
    n = 0
    with Path(path).open("a") as f:
        for r in rows:
            steps = r.pop("_trace", None)
            if steps is None:
                continue
            key = {k: r.get(k) for k in _KEY} | {"schema": TRACE_SCHEMA}
            for step in steps:
                f.write(json.dumps(key | step) + "\n")
                n += 1
    return n


def read_trace(path: Path) -> dict[tuple, list[dict[str, Any]]]:
    """The trace of each row, by (policy, instance, rule, seed, draw): the last run of a row wins."""
    rows: dict[tuple, list[dict[str, Any]]] = defaultdict(list)
    for line in Path(path).read_text().splitlines():
        if not line.strip():
            continue
        try:
            e = json.loads(line)
        except json.JSONDecodeError:  # a torn last line
            continue
        key = tuple(e.get(k) for k in _KEY)
        if e["t"] == 1:  # a row starts again (a rerun): keep the newest
            rows[key] = []
        rows[key].append(e)
    return dict(rows)


@dataclasses.dataclass(frozen=True)
class TraceSummaryConfig:
    """Summarise a ``--trace`` file: per rule, chunks per episode, modes, milestones held, call latency."""

    path: Path = Path("runs/leaderboard/trace.jsonl")  # a run's trace.jsonl (b2ff leaderboard --trace)
    out: Path | None = None  # also write the markdown here (default: print only)


def _ms(xs: list[float]) -> str:
    if not xs:
        return "-"
    s = sorted(xs)
    return f"{1e3 * statistics.median(s):.2f} / {1e3 * s[int(0.9 * (len(s) - 1))]:.2f}"


def summarize(trace: dict[tuple, list[dict[str, Any]]]) -> str:
    """The summary table (markdown) of a trace."""
    by_rule: dict[str, list[list[dict[str, Any]]]] = defaultdict(list)
    for key, steps in trace.items():
        by_rule[key[2]].append(steps)
    lines = [
        f"<!-- schema: {TRACE_SCHEMA}-summary -->",
        f"{len(trace)} rows, {sum(len(s) for s in trace.values())} decision points",
        "",
        "| rule | rows | chunks / row | action-only share | milestones held (bank index: chunks) "
        "| joint ms median / p90 | action-only ms median / p90 |",
        "|---|---|---|---|---|---|---|",
    ]
    for rule, rows in sorted(by_rule.items()):
        steps = [e for r in rows for e in r]
        act = [e for e in steps if e["mode"] == "action-only"]
        held: dict[Any, int] = defaultdict(int)
        for e in act:
            held[e.get("milestone")] += 1
        held_s = ", ".join(f"{m}: {n}" for m, n in sorted(held.items(), key=lambda x: (x[0] is None, x[0]))) or "-"
        lines.append(
            f"| {rule} | {len(rows)} | {len(steps) / len(rows):.1f} | {len(act) / max(1, len(steps)):.2f} | {held_s} "
            f"| {_ms([e['seconds'] for e in steps if e['mode'] == 'joint'])} | {_ms([e['seconds'] for e in act])} |"
        )
    return "\n".join(lines) + "\n"


def trace_summary(cfg: TraceSummaryConfig) -> str:
    """``b2ff trace-summary``: print (and with ``--out`` write) the summary of a trace file."""
    if not cfg.path.exists():
        raise FileNotFoundError(f"{cfg.path} does not exist: run a leaderboard with --trace first")
    text = summarize(read_trace(cfg.path))
    print(text)
    if cfg.out is not None:
        cfg.out.parent.mkdir(parents=True, exist_ok=True)
        cfg.out.write_text(text)
    return text
