"""Publish a finished leaderboard run into ``benchmarks/results/`` (the README quotes its headline).

    .venv/bin/b2ff leaderboard --n 0 --qualitative 1 --out runs/leaderboard_full        # the run (resumable)
    .venv/bin/python benchmarks/publish_leaderboard.py runs/leaderboard_full [--name leaderboard_test_full]

Appends to ``benchmarks/results/<name>.md``: when and from which commit, the run's ``leaderboard.md``
(table per suite and failure type, Wilson intervals, McNemar against ``no-fix``, uninjected
instances, policy fingerprints), and a compact table of *All* per suite with the average. Refuses a
run with missing rows (an interrupted board is not a result).
"""

from __future__ import annotations

import argparse
import datetime
import json
import subprocess
import sys
from pathlib import Path

from b2ff_policy.board import shown
from b2ff_policy.provenance import without_schema_comment


def _label_mix(out: Path, suites: list[str], split: str) -> list[str]:
    """The oracle dataset's label mix per suite: only mixed contexts carry a selection signal."""
    from b2ff_policy.oracle_data import label_mix, load_oracle_dataset

    rows = []
    for s in suites:
        path = out / f"oracle_{s}_{split}.hdf5"
        if path.exists():
            mix = label_mix(load_oracle_dataset(path))
            rows.append(f"| {s} | {sum(mix.values())} | " + " | ".join(str(mix.get(k, 0)) for k in _MIX) + " |")
    if not rows:
        return []
    head = ["", "Oracle label mix (contexts where the trigger fired):", ""]
    return head + ["| suite | contexts | " + " | ".join(_MIX) + " |", "|---|---|---|---|---|", *rows]


_MIX = ("all-fail", "all-success", "mixed")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("out", type=Path, help="the leaderboard's --out directory")
    p.add_argument("--name", default="leaderboard_test_full", help="results file name (without .md)")
    args = p.parse_args()
    sm = json.loads((args.out / "leaderboard.json").read_text())
    if sm["missing_rows"]:
        sys.exit(f"{args.out}: {sm['missing_rows']} (instance, rule) rows are missing: finish the run first")
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    suites, rules, cells = sm["suites"], sm.get("table_rules", sm["rules"]), sm["cells"]
    head = "| rule | " + " | ".join(f"{s} (n={sm['rated_instances'][s]})" for s in suites) + " | Avg |"
    lines = [head, "|" + "---|" * (len(suites) + 2)]
    for r in rules:
        row = [shown(r)]
        for s in suites:
            c = cells[r][f"{s}/all"]
            t = sm["mcnemar_vs_no_fix"].get(r, {}).get(s)
            cell = f"{100 * c['rate']:.1f} [{100 * c['lo']:.0f}–{100 * c['hi']:.0f}]"
            row.append(cell + (f" p={t['p']:.3f} (+{t['rule_only']}/−{t['no_fix_only']})" if t else ""))
        row.append(f"{100 * cells[r]['avg']['rate']:.1f}")
        lines.append("| " + " | ".join(row) + " |")
    lines += _label_mix(args.out, suites, sm["config"]["split"])
    st = sm["sim_steps"]
    lines += [
        "",
        f"Shared-prefix branching executed {st['executed']:,} sim steps for episodes that would take "
        f"{st['independent']:,} run independently ({100 * st['saved_fraction']:.1f}% saved).",
    ]
    md = without_schema_comment((args.out / "leaderboard.md").read_text())
    md = md.replace("\n## ", "\n#### ").replace("\n# ", "\n### ").lstrip("# ")
    stamp = datetime.datetime.now().strftime("%Y-%m-%d %H:%M")
    text = (
        f"\n## {stamp}: `{args.out}`, published at git {commit}\n\n"
        "All per suite (rated instances), p: exact McNemar vs no-fix:\n\n" + "\n".join(lines) + f"\n\n### {md}"
    )
    dest = Path("benchmarks/results") / f"{args.name}.md"
    dest.parent.mkdir(parents=True, exist_ok=True)
    with dest.open("a") as f:
        f.write(text)
    print("\n".join(lines))
    print(f"appended to {dest}")


if __name__ == "__main__":
    main()
