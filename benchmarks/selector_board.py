"""The ``b2ff`` rule on a finished ``test`` board, scored offline (paper Table 1 layout, App. H.2 rank
diagnostic): every rule's rows of the board plus ``b2ff``'s from the oracle's labels.

    python benchmarks/selector_board.py --run runs/leaderboard_full            # the shipped selector
    python benchmarks/selector_board.py --run runs/leaderboard_full --selector runs/selector --publish

With a deterministic policy the ``b2ff`` rule reproduces the labelled branch of the candidate it ranks
first (``b2ff_policy.selector.evaluate``), so no episode runs here. A board that already holds online
``b2ff`` rows (``b2ff leaderboard`` with the selector) keeps them, and the offline score is checked
against them instance by instance. Writes ``<out>/leaderboard.md`` (the
board's tables with ``b2ff``), ``<out>/selector_board.json``; the summary: Wilson intervals, McNemar
against ``no-fix``, against the best other deployable rule and ``jittered-nominal``, per failure type,
the average, the captured fraction of the oracle's headroom (b2ff - no-fix) / (oracle - no-fix), and
the success of the rank-1..5 candidate per suite.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import tyro
from _publish import show  # benchmarks/_publish.py


@dataclasses.dataclass(frozen=True)
class Args:
    run: Path = Path("runs/leaderboard_full")  # a test board with every rule and the oracle (episodes.jsonl)
    selector: Path | None = None  # default: the shipped one (b2ff_policy/checkpoints/selectors/reference)
    out: Path = Path("runs/bench/selector_board")
    publish: bool = False  # append the tables to benchmarks/results/selector_test_board.md


def _mcnemar(done, label_of, suites, insts, a, b, seed=0):
    from b2ff_policy.stats import mcnemar_exact

    pairs = []
    for s in suites:
        for i in insts[s]:
            x, y = done.get((label_of[s], i, a, seed, 0)), done.get((label_of[s], i, b, seed, 0))
            if x and y:
                pairs.append((x["success"], y["success"]))
    k, m = sum(p and not q for p, q in pairs), sum(q and not p for p, q in pairs)
    return {"rule_only": k, "other_only": m, "p": mcnemar_exact(k, m), "pairs": len(pairs)}


def main(args: Args) -> None:
    from b2ff_gym.jobs import load_done
    from b2ff_policy import board_render
    from b2ff_policy.board import report
    from b2ff_policy.harness import EvalConfig
    from b2ff_policy.leaderboard import LeaderboardConfig
    from b2ff_policy.leaderboard.run import config_record
    from b2ff_policy.rules import is_deployable
    from b2ff_policy.runs import row_key
    from b2ff_policy.selector.evaluate import offline_rows, summarize
    from b2ff_policy.selector.rule import SHIPPED

    sel = args.selector or SHIPPED
    done = load_done(args.run / "episodes.jsonl", row_key)
    rows = offline_rows(sel, args.run)
    online = {k: v for k, v in done.items() if k[2] == "b2ff"}
    differ = []
    for r in rows:
        k = (r["policy"], r["instance"], "b2ff", r["seed"], 0)
        if online:
            if k not in online:
                raise SystemExit(f"{args.run} has online b2ff rows but none for {r['instance']}: finish that board")
            if bool(online[k]["success"]) != r["success"]:
                differ.append(r["instance"])
            continue
        base = done[(r["policy"], r["instance"], "no-fix", r["seed"], 0)]
        done[k] = {**base, "rule": "b2ff", "success": r["success"]}
    rules = list(dict.fromkeys(k[2] for k in done))
    rules = [r for r in rules if r not in ("b2ff", "oracle")] + ["b2ff", "oracle"]
    suites = sorted({k[1].split("-")[0].capitalize() for k in done}, key=["Object", "Spatial", "Goal", "Long"].index)
    label_of = {s: next(k[0] for k in done if k[1].startswith(s.lower())) for s in suites}
    ids = {s: sorted({k[1] for k in done if k[1].startswith(s.lower())}) for s in suites}
    insts = {
        s: [{"id": i, "failure": {"type": done[(label_of[s], i, "no-fix", 0, 0)]["type"]}} for i in ids[s]]
        for s in suites
    }
    args.out.mkdir(parents=True, exist_ok=True)
    cfg = LeaderboardConfig(out=args.out, split="test", eval=EvalConfig(rules=tuple(rules)))
    sm = report(suites, label_of, insts, tuple(rules), done, config=config_record(cfg), title="`test` split, seed 0")
    board_render.write(args.out, sm)
    rated = {s: [i["id"] for i in insts[s] if i["id"] not in set(sm["uninjected"][s])] for s in suites}
    avg = {r: sm["cells"][r]["avg"]["rate"] for r in rules}
    others = [r for r in rules if is_deployable(r) and r not in ("b2ff", "no-fix")]
    best = max(others, key=lambda r: avg[r])
    tests = {
        o: _mcnemar(done, label_of, suites, rated, "b2ff", o)
        for o in dict.fromkeys(["no-fix", best, "jittered-nominal"])
    }
    head = (
        (avg["b2ff"] - avg["no-fix"]) / (avg["oracle"] - avg["no-fix"])
        if avg["oracle"] > avg["no-fix"]
        else float("nan")
    )
    mix = {  # the test labels' groups (App. D.3), by kind
        s: {
            k: sum(1 for r in rows if r["suite"] == s and r["context"] and _kind(r["rank_success"]) == k)
            for k in ("all-fail", "all-success", "mixed")
        }
        for s in suites
    }
    diag = summarize([r for r in rows if r["instance"] in {i for s in suites for i in rated[s]}])
    res = {
        "run": str(args.run),
        "selector": str(sel),
        "avg": avg,
        "best_other_deployable": best,
        "mcnemar_b2ff_vs": tests,
        "oracle_headroom_captured": head,
        "rank_success": {s: diag[s]["rank_success"] for s in suites},
        "contexts": {s: diag[s]["contexts"] for s in suites},
        "label_mix": mix,
        "online_rows": len(online),
        "offline_differs_from_online": differ,
    }
    (args.out / "selector_board.json").write_text(json.dumps(res, indent=1) + "\n")
    md = (args.out / "leaderboard.md").read_text().split("\n")
    how = (
        f"Online `b2ff` rows ({len(online)}) of `{args.run}`; the offline score from its labels "
        + (f"differs on {len(differ)}: {', '.join(differ)}." if differ else "agrees on every instance.")
        if online
        else f"Offline `b2ff` (selector `{sel}`) on `{args.run}`."
    )
    lines = [how, "", *md[md.index("") + 1 :]]
    lines += ["", "| b2ff vs | b2ff only | other only | pairs | McNemar p |", "|---|---|---|---|---|"]
    lines += [f"| {o} | {t['rule_only']} | {t['other_only']} | {t['pairs']} | {t['p']:.4f} |" for o, t in tests.items()]
    lines += ["", f"Oracle headroom captured, (b2ff − no-fix) / (oracle − no-fix) on the average: **{head:.2f}**", ""]
    lines += ["| suite | test contexts | all-fail | all-success | mixed |", "|---|---|---|---|---|"]
    lines += [f"| {s} | {sum(mix[s].values())} | {' | '.join(str(v) for v in mix[s].values())} |" for s in suites]
    lines += ["", "| suite | contexts | rank 1 | rank 2 | rank 3 | rank 4 | rank 5 |", "|---|---|---|---|---|---|---|"]
    for s in suites:
        cells = " | ".join("-" if np.isnan(x) else f"{100 * x:.1f}" for x in diag[s]["rank_success"])
        lines.append(f"| {s} | {diag[s]['contexts']} | {cells} |")
    text = "\n".join(lines)
    show("selector_test_board", text, args.publish)


def _kind(labels: list[bool]) -> str:
    return "all-fail" if not any(labels) else "all-success" if all(labels) else "mixed"


if __name__ == "__main__":
    main(tyro.cli(Args))
