"""The board's files from its summary (``board.report``): ``leaderboard.json``, ``.csv``, ``.md`` and
``success_by_type.png``."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from b2ff_policy.board import (
    FLIPS,
    MEANING,
    NO_FIX,
    ORACLE,
    ORACLE_NO_FIX,
    SHOWN,
    TYPE_SHORT,
    TYPES,
    deployable_row,
    shown,
)
from b2ff_policy.provenance import LEADERBOARD_SCHEMA, schema_comment


def write(out: Path, summary: dict[str, Any]) -> None:
    """``leaderboard.json`` / ``.csv`` / ``.md`` and ``success_by_type.png`` of a summary into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "leaderboard.json").write_text(json.dumps(summary, indent=1, default=str) + "\n")
    _write_csv(out, summary)
    write_markdown(out, summary)
    _plot(out, summary)


def _pct(c: dict[str, Any], ci: bool = False) -> str:
    if not c.get("n") and "k" in c:
        return "-"
    if c.get("rate") is None or math.isnan(c["rate"]):
        return "-"
    s = f"{100 * c['rate']:.1f}"
    return s + (f" [{100 * c['lo']:.0f}–{100 * c['hi']:.0f}]" if ci else "")


def _signed(c: dict[str, Any]) -> str:
    if not c or math.isnan(c.get("diff", math.nan)):
        return "-"
    return f"{100 * c['diff']:+.1f} [{100 * c['lo']:+.0f}, {100 * c['hi']:+.0f}] p={c['p']:.3g}"


def write_markdown(out: Path, sm: dict[str, Any]) -> None:
    """``leaderboard.md``: the draw-0 table, the board over draws and the ceiling, per failure type."""
    suites, rules, cells = sm["suites"], sm.get("table_rules", sm["rules"]), sm["cells"]
    k = int(sm.get("draws", 1))
    lines = [
        schema_comment(LEADERBOARD_SCHEMA),
        f"# B2FF leaderboard — {sm.get('title', '')}",
        "",
        "Success (%) per suite and failure type (Grip. = gripper XY offset, Obj. = object XY shift, Lay. = object",
        "laydown) on draw 0 (the run without noise); *All* with its Wilson 95% interval. *p*: exact McNemar test",
        "against `no-fix` on the paired instances (draw 0). One draw of a partly chaotic outcome per instance"
        + (": see the board over draws below." if k > 1 else " (run `--draws K` to average over noise draws)."),
        "",
    ]
    lines += [f"- **{shown(r)}**: {MEANING[r]} (not deployable)." for r in (ORACLE, ORACLE_NO_FIX) if r in cells]
    lines += [
        "",
        "Instances: "
        + ", ".join(f"{s} {sm['instances'][s]}" for s in suites)
        + ". Policies: "
        + ", ".join(f"{s} `{sm['policies'][s]}` ({(sm['policy_fingerprints'].get(s) or '?')})" for s in suites)
        + ".",
    ]
    if sm.get("machines"):
        lines.append(
            "Rows made on: "
            + "; ".join(f"{m.get('cpu')} ({m.get('simd')})" for m in sm["machines"])
            + " (rows repeat bit for bit on one machine, not across machines: compare boards over draws)."
        )
    lines.append("")
    lines += [f"- {x}" for x in sm.get("notes", [])]
    for s in suites:
        un = sm["uninjected"][s]
        if un:
            lines.append(
                f"- {s}: {len(un)} instance(s) not injected under this policy (the episode ended before the "
                f"failure step, or no valid perturbation), left out of the rates and pairs "
                f"({sm['rated_instances'][s]} rated): {', '.join(f'`{i}`' for i in un)}"
            )
        if any(b.startswith("unbranched") for b in sm["branching"].get(s, [])):
            lines.append(f"- {s}: {'; '.join(sm['branching'][s])}.")
    if lines[-1] != "":
        lines.append("")
    lines += ["| rule | " + " | ".join(suites) + " | Avg |", "|" + "---|" * (len(suites) + 2)]
    for r in rules:  # the compact table: All with its interval per suite, and the average
        name = r if deployable_row(r) else f"**{shown(r)}**"
        cols = [_pct(cells[r][f"{s}/all"], ci=True) for s in suites]
        lines.append(f"| {name} | " + " | ".join(cols) + f" | {100 * cells[r]['avg']['rate']:.1f} |")
    if k > 1:
        lines += _draws_section(sm, rules, k)
    lines += ["", "Per failure type (draw 0), with McNemar against `no-fix` (+rule only / −no-fix only):", ""]
    head = ["rule"]
    for s in suites:
        head += [f"{s} All", *(f"{s} {TYPE_SHORT[t]}" for t in TYPES), f"{s} p"]
    head.append("Avg")
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rules:
        row = [r if deployable_row(r) else f"**{shown(r)}**"]
        for s in suites:
            row.append(_pct(cells[r][f"{s}/all"], ci=True))
            row += [_pct(cells[r][f"{s}/{t}"]) for t in TYPES]
            t = sm["mcnemar_vs_no_fix"].get(r, {}).get(s)
            row.append(f"{t['p']:.3f} (+{t['rule_only']}/−{t['no_fix_only']})" if t else "")
        row.append(f"{100 * cells[r]['avg']['rate']:.1f}")
        lines.append("| " + " | ".join(row) + " |")
    st = sm["sim_steps"]
    lines += [
        "",
        f"Shared-prefix branching: {st['executed']:,} sim steps executed for episodes that would take "
        f"{st['independent']:,} run independently ({100 * st['saved_fraction']:.1f}% saved). "
        f"Wall time of this run: {sm['wall_seconds']} s for {sm['ran_instances']} instances not already done.",
    ]
    tm = sm.get("time") or {}
    if tm.get("seconds"):
        lines[-1] += (
            f" The rows' episodes took {tm['seconds']:,.0f} s, {tm['policy_seconds']:,.0f} s of it "
            f"({100 * tm['policy_seconds'] / tm['seconds']:.0f}%) in policy calls and the rest in simulation."
        )
    if sm["missing_rows"]:
        lines.append(f"\n**{sm['missing_rows']} (instance, rule) results are missing** (a failed or interrupted run).")
    if sm.get("qualitative"):
        lines += ["", "## Qualitative episodes", ""]
        for q in sm["qualitative"]:
            lines.append(f"- `{q['instance']}` ({q['type']}): bank filmstrip [{q['filmstrip']}]({q['filmstrip']})")
            for v in q["videos"]:
                lines.append(
                    f"  - `{v['rule']}`: {'success' if v['success'] else 'failure'} — [{v['mp4']}]({v['mp4']})"
                )
    lines += [
        "",
        "Files: `episodes.jsonl` (per episode), `leaderboard.csv`, `leaderboard.json`, `success_by_type.png`.",
    ]
    (out / "leaderboard.md").write_text("\n".join(lines) + "\n")


def _draws_section(sm: dict[str, Any], rules: list[str], k: int) -> list[str]:
    suites, over, paired = sm["suites"], sm["over_draws"], sm["paired_vs_no_fix"]
    noise = sm.get("draw_noise", {})
    lines = [
        "",
        f"## Over {k} draws",
        "",
        f"Draw j > 0 adds N(0, {noise.get('sigma')}²) to every executed action from {_start(noise.get('from'))}; "
        "every rule of a draw meets the same noise. Success averaged over each instance's draws, with a 95% "
        "bootstrap interval over instances (draws stay with their instance); Δ: the paired difference to "
        "`no-fix` of the per-instance means, its paired bootstrap interval and a sign-flip test "
        f"({FLIPS:,} flips, seed 0). A rule shown with fewer draws ran on draw 0 only (K=).",
        "",
        "| rule | " + " | ".join(f"{s} | {s} Δ vs no-fix" for s in suites) + " | Avg |",
        "|" + "---|" * (2 * len(suites) + 2),
    ]
    for r in rules:
        name = r if deployable_row(r) else f"**{shown(r)}**"
        cols = []
        for s in suites:
            c = over[r][s]
            kk = "" if c.get("draws", k) >= k else f" (K={c.get('draws')})"
            cols += [_pct(c, ci=True) + kk, _signed(paired.get(r, {}).get(s, {}))]
        lines.append(f"| {name} | " + " | ".join(cols) + f" | {100 * over[r]['avg']['rate']:.1f} |")
    ceil = sm.get("ceilings") or {}
    if any(v.get("C_f", {}).get("draws", 0) >= 2 for v in ceil.values()):
        lines += [
            "",
            "**Learnable ceiling**: what a selector that knew each context's expected success could reach. "
            "LODO: chosen on K − 1 draws (ties averaged), scored on the held-out one (biased low); plug-in: "
            "the max of the K-draw means (biased high). *flips*: the share of (context, option) outcomes not "
            "the same in every draw. Over the rated instances (where the trigger never fired, the episode is "
            "the one option).",
            "",
            "| suite | instances | flips | no-fix | oracle (C_f) draw 0 / over draws | ceiling (C_f) LODO / "
            "plug-in | oracle (C_f ∪ no-fix) draw 0 / over draws | ceiling (C_f ∪ no-fix) LODO / plug-in |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for s in suites:
            a, b = ceil.get(s, {}).get("C_f", {}), ceil.get(s, {}).get("C_f+no-fix", {})
            if not a:
                continue
            nf = over.get(NO_FIX, {}).get(s, {}).get("rate", math.nan)
            lines.append(
                f"| {s} | {a['contexts']} | {_p(a['flip_share'])} | {_p(nf)} | {_p(a['oracle_draw0'])} / "
                f"{_p(a['oracle_over_draws'])} | {_p(a['ceiling_lodo'])} / {_p(a['ceiling_plug_in'])} | "
                f"{_p(b.get('oracle_draw0'))} / {_p(b.get('oracle_over_draws'))} | {_p(b.get('ceiling_lodo'))} / "
                f"{_p(b.get('ceiling_plug_in'))} |"
            )
    return lines


def _start(where: str | None) -> str:
    if where == "start":
        return "the first step (each draw moves the failure context: a context of its own)"
    return "the controlled trigger's decision point (the failure context is the same in every draw)"


def _p(x: float | None) -> str:
    return "-" if x is None or math.isnan(x) else f"{100 * x:.1f}"


def _write_csv(out: Path, sm: dict[str, Any]) -> None:

    with open(out / "leaderboard.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(
            ["suite", "rule", "type", "n", "successes", "rate", "wilson_lo", "wilson_hi", "mcnemar_p_vs_no_fix"]
            + ["draws", "rate_over_draws", "boot_lo", "boot_hi", "diff_vs_no_fix", "diff_lo", "diff_hi", "sign_flip_p"]
        )
        for r in sm.get("table_rules", sm["rules"]):
            for s in sm["suites"]:
                p = sm["mcnemar_vs_no_fix"].get(r, {}).get(s, {}).get("p", "")
                o = sm.get("over_draws", {}).get(r, {}).get(s, {})
                d = sm.get("paired_vs_no_fix", {}).get(r, {}).get(s, {})
                for t in ("all", *TYPES):
                    c = sm["cells"][r][f"{s}/{t}"]
                    extra = (
                        [o.get("draws"), o.get("rate"), o.get("lo"), o.get("hi")]
                        + [d.get("diff"), d.get("lo"), d.get("hi"), d.get("p")]
                        if t == "all"
                        else [""] * 8
                    )
                    w.writerow([s, r, t, c["n"], c["k"], c["rate"], c["lo"], c["hi"], p if t == "all" else ""] + extra)


def _plot(out: Path, sm: dict[str, Any]) -> None:
    """Success by failure type per rule; the oracles as dashed / dotted lines per type (paper Fig.
    'Failure-injected LIBERO analysis' (a))."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    every = sm.get("table_rules", sm["rules"])
    suites, rules = sm["suites"], [r for r in every if r not in SHOWN and deployable_row(r)]
    bounds = [r for r in every if r not in rules]
    fig, axes = plt.subplots(
        1, len(suites), figsize=(1.2 + 0.55 * len(rules) * len(TYPES) / 2 * len(suites), 3.2), squeeze=False
    )
    width = 0.8 / max(1, len(rules))
    cmap = plt.get_cmap("tab10")
    for ax, s in zip(axes[0], suites, strict=True):
        for j, r in enumerate(rules):
            xs = np.arange(len(TYPES)) + (j - (len(rules) - 1) / 2) * width
            ys = [100 * sm["cells"][r][f"{s}/{t}"]["rate"] for t in TYPES]
            ax.bar(xs, ys, width, label=r, color=cmap(j % 10))
        for b, style in zip(bounds, ("dashed", "dotted", "dashdot"), strict=False):
            for i, t in enumerate(TYPES):
                y = 100 * sm["cells"][b][f"{s}/{t}"]["rate"]
                ax.hlines(y, i - 0.45, i + 0.45, colors="k", linestyles=style, label=shown(b) if i == 0 else None)
        ax.set_xticks(np.arange(len(TYPES)), [TYPE_SHORT[t] for t in TYPES])
        ax.set_ylim(0, 100)
        ax.set_title(f"{s} ({sm['instances'][s]} instances)", fontsize=9)
        ax.set_ylabel("success (%)")
    axes[0][-1].legend(fontsize=6, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    fig.savefig(out / "success_by_type.png", dpi=150)
    plt.close(fig)
