"""The paper's Table 1 for the reference policy: failure-injected LIBERO (controlled and online trigger) and
standard LIBERO, per suite and on average, rows no-fix, the best fixed rule, ``b2ff`` and ``b2ff`` with
the online trigger.

    python benchmarks/table1.py --n 30 --n-init 10 [--draws K] [--publish]

Runs (resumably; reusable with --test-run / --standard-run):

    b2ff leaderboard --split test --n N --rules no-fix fixed-previous fixed-current fixed-near b2ff \
        --trigger online [--draws K] --out <out>/test
    b2ff leaderboard --split standard --n <n-init x tasks> --rules no-fix b2ff --trigger online --out <out>/standard

The board pairs every row with ``no-fix`` on the same instance. On standard LIBERO the policy alone is
``no-fix``; ``b2ff`` with the online trigger branches from the first trigger (an episode where it never
fires is the nominal one), and the bar is the paired one-sided 95 % lower bound of the difference
(percentile bootstrap over episodes) at or above -1 point. The paper's controlled standard-LIBERO column
uses a human-annotated failure onset; there is none here, so that cell says so. The best fixed rule is the
best of the three fixed progress rules (App. F) on the same test instances: chosen on test, so optimistic
for that baseline. Success over draws where the board ran several (each instance's mean).
"""

from __future__ import annotations

import dataclasses
import functools
import json
from collections import defaultdict
from pathlib import Path

import numpy as np
import tyro
from _board_run import run_board  # benchmarks/_board_run.py
from _publish import show  # benchmarks/_publish.py

FIXED = ("fixed-previous", "fixed-current", "fixed-near")
BAR = -0.01  # standard LIBERO: the paired one-sided 95 % lower bound of b2ff (online) - policy alone


@dataclasses.dataclass(frozen=True)
class Args:
    suites: tuple[str, ...] = ("Object", "Spatial", "Goal", "Long")
    n: int = 30  # test instances per suite
    n_init: int = 10  # standard init states per task (50: the paper's full standard column)
    draws: int = 1  # K noise draws on the failure-injected board
    policy: str = "reference"
    calibration: str | None = None  # the online trigger's calibration (default: the shipped one)
    workers: int = 2
    out: Path = Path("runs/table1")
    test_run: Path | None = None
    standard_run: Path | None = None
    run: bool = True  # --no-run: read the board dirs as they are
    # also the standard bar over init states >= K only (e.g. those nobody looked at when the trigger was
    # last changed); 0: none
    fresh_from: int = 0
    publish: bool = False


def _board(args: Args, split: str, n: int, rules: tuple[str, ...], out: Path, draws: int) -> None:
    flags = ["--split", split, "--n", str(n), "--suites", *args.suites, "--policy", args.policy, "--rules", *rules]
    run_board(
        [*flags, "--trigger", "online", "--draws", str(draws)], out, workers=args.workers, calibration=args.calibration
    )


@functools.cache
def _rows(run: Path) -> list[dict]:
    """A board's rows, read once per run dir (the table reads them several ways)."""
    return [json.loads(x) for x in (run / "episodes.jsonl").read_text().splitlines() if x.strip()]


def per_instance(run: Path) -> dict[tuple[str, str], dict[str, float]]:
    """(suite, rule label) -> {instance: success averaged over its draws}, rated rows only."""
    rows = _rows(run)
    rated = {r["instance"] for r in rows if r["injected"] or r["type"] == "none"}
    acc: dict[tuple[str, str], dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    for r in rows:
        if r["instance"] in rated and not r.get("transport_error"):
            acc[(r["suite"], r["rule"])][r["instance"]].append(float(bool(r["success"])))
    return {k: {i: float(np.mean(v)) for i, v in d.items()} for k, d in acc.items()}


def _rate(table: dict, suite: str, rule: str) -> float:
    d = table.get((suite, rule), {})
    return float(np.mean(list(d.values()))) if d else float("nan")


def _fmt(x: float) -> str:
    return "-" if x != x else f"{100 * x:.1f}"


def main(args: Args) -> None:
    from b2ff_gym.instances import standard_instances
    from b2ff_gym.suites import get_suite, num_tasks

    suites = [get_suite(s).name for s in args.suites]
    test_run, std_run = args.test_run or args.out / "test", args.standard_run or args.out / "standard"
    if args.run:
        _board(args, "test", args.n, ("no-fix", *FIXED, "b2ff"), test_run, args.draws)
        n_std = args.n_init * max(num_tasks(s) for s in suites)
        _board(args, "standard", n_std, ("no-fix", "b2ff"), std_run, 1)
    inj, std = per_instance(test_run), per_instance(std_run)

    def avg(xs: list[float]) -> float:
        return float(np.mean(xs)) if xs and not any(x != x for x in xs) else float("nan")

    best = max(FIXED, key=lambda r: avg([_rate(inj, s, r) for s in suites]))
    best_on = max(FIXED, key=lambda r: avg([_rate(inj, s, f"{r}@online") for s in suites]))
    rows = [  # (method, its failure-injected rows, its standard rows)
        (f"policy alone (`no-fix`, `{args.policy}`)", "no-fix", "no-fix"),
        (f"best fixed rule, controlled (`{best}`, chosen on test)", best, None),
        (f"best fixed rule, online trigger (`{best_on}`, chosen on test)", f"{best_on}@online", None),
        ("`b2ff` (controlled trigger)", "b2ff", "controlled"),
        ("`b2ff` (online trigger)", "b2ff@online", "b2ff@online"),
    ]
    head = ["method", *(f"inj. {s}" for s in suites), "inj. avg", *(f"std. {s}" for s in suites), "std. avg"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, injected, standard in rows:
        a = [_rate(inj, s, injected) for s in suites]
        if standard == "controlled":
            b = ["n/a (no annotated onset)"] * len(suites) + ["n/a"]
        elif standard is None:
            b = ["-"] * (len(suites) + 1)
        else:
            vals = [_rate(std, s, standard) for s in suites]
            b = [_fmt(x) for x in vals] + [_fmt(avg(vals))]
        lines.append("| " + " | ".join([name, *(_fmt(x) for x in a), _fmt(avg(a)), *b]) + " |")
    compared = [(best, f"{best} (controlled)"), (f"{best_on}@online", f"{best_on} (online)")]
    compared += [("b2ff", "b2ff (controlled)"), ("b2ff@online", "b2ff (online)")]
    pairs = ["", *injected_pairs(inj, suites, compared)]
    bar = ["", *standard_bar(std, suites)]
    if args.fresh_from:
        inits = {i["id"]: i["init_state_id"] for s in suites for i in standard_instances(s)}
        fresh = {k: {i: v for i, v in d.items() if inits.get(i, -1) >= args.fresh_from} for k, d in std.items()}
        bar += ["", f"Standard init states {args.fresh_from} and later only:", "", *standard_bar(fresh, suites)]
    fired = _fired(std_run)
    md = "\n".join(
        [
            f"Failure-injected: `test` instances rated per suite {_count(inj, suites)} (`{test_run}`, each instance's "
            f"mean over its draws: {_draws(test_run)}); standard: episodes per suite"
            f" {_count(std, suites)} (`{std_run}`). Success (%). "
            f"Online-trigger calibration of the rows: failure-injected {_calibrations(test_run)}, standard "
            f"{_calibrations(std_run)}.",
            "",
            *lines,
            *pairs,
            *bar,
            "",
            f"Online trigger on the standard episodes: fired in {fired}. The controlled standard-LIBERO column of "
            "the paper (91.3 -> 93.7) needs a human-annotated failure onset; there is none here.",
        ]
    )
    show("table1", md, args.publish)


def paired_diffs(table: dict, suites: list[str], rule: str) -> dict[str, list[float]]:
    """Per suite and "all": ``rule`` minus ``no-fix`` on each instance both have (``per_instance`` values)."""
    out: dict[str, list[float]] = {}
    for s in suites:
        base, ours = table.get((s, "no-fix"), {}), table.get((s, rule), {})
        out[s] = [ours[i] - base[i] for i in base if i in ours]
    out["all"] = [x for s in suites for x in out[s]]
    return out


def injected_pairs(inj: dict, suites: list[str], methods: list[tuple[str, str]]) -> list[str]:
    """Failure-injected: each method minus ``no-fix`` per instance (means over its draws), with the 95 %
    percentile-bootstrap interval over instances, per suite and over all rated instances."""
    from b2ff_policy.stats import bootstrap_ci

    out = ["| minus `no-fix`, failure-injected | " + " | ".join([*suites, "all"]) + " |"]
    out.append("|" + "---|" * (len(suites) + 2))
    for rule, name in methods:
        cells = []
        for d in paired_diffs(inj, suites, rule).values():
            lo, hi = bootstrap_ci(d)
            cells.append(f"{100 * np.mean(d):+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}]" if d else "-")
        out.append(f"| {name} | " + " | ".join(cells) + " |")
    return out


def _draws(run: Path) -> str:
    """How many draws the rated no-fix rows have per instance (e.g. "K = 4")."""
    rows = _rows(run)
    per: dict[str, int] = defaultdict(int)
    for r in rows:
        if r["rule"] == "no-fix" and r["injected"] and not r.get("transport_error"):
            per[r["instance"]] += 1
    ks = sorted(set(per.values()))
    return "K = " + (str(ks[0]) if len(ks) == 1 else f"{ks[0]}-{ks[-1]}") if ks else "no rows"


def standard_bar(std: dict, suites: list[str]) -> list[str]:
    """Standard LIBERO: the paired difference per episode and its one-sided 95 % lower bound, per suite and all."""
    from b2ff_policy.stats import bootstrap_ci

    bar = ["| suite | episodes | policy alone | b2ff (online) | diff | one-sided 95 % lower bound | bar (>= -1) |"]
    bar.append("|---|---|---|---|---|---|---|")
    for s, d in paired_diffs(std, suites, "b2ff@online").items():
        if not d:
            continue
        lo = bootstrap_ci(d, level=0.90)[0]  # the lower end of a two-sided 90 % interval
        pa = _rate(std, s, "no-fix") if s != "all" else float("nan")
        pb = _rate(std, s, "b2ff@online") if s != "all" else float("nan")
        ok = "pass" if lo >= BAR else "fail"
        bar.append(f"| {s} | {len(d)} | {_fmt(pa)} | {_fmt(pb)} | {100 * np.mean(d):+.1f} | {100 * lo:+.1f} | {ok} |")
    return bar


def _calibrations(run: Path) -> str:
    rows = _rows(run)
    shas = sorted({r["trigger_sha"] for r in rows if r.get("trigger_sha")})
    return ", ".join(f"`{x}`" for x in shas) or "none"


def _count(table: dict, suites: list[str]) -> str:
    return ", ".join(f"{s} {len(table.get((s, 'no-fix'), {}))}" for s in suites)


def _fired(run: Path) -> str:
    rows = _rows(run)
    on = [r for r in rows if r["rule"] == "b2ff@online" and int(r.get("draw", 0)) == 0]
    by: dict[str, list[bool]] = defaultdict(list)
    for r in on:
        by[r["suite"]].append(r["f"] is not None)
    return ", ".join(f"{s} {sum(v)} of {len(v)} episodes" for s, v in by.items()) or "no rows"


if __name__ == "__main__":
    main(tyro.cli(Args))
