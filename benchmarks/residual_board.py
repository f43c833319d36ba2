"""The residual RL baseline on the board, paired instance by instance and draw by draw with the base policy
(issue "Recovery as an RL problem").

    python benchmarks/residual_board.py --checkpoint runs/residual/Object/final [--n 60 --draws 3] [--publish]

Runs (resumably) one leaderboard per policy on the same Object `test` instances and noise draws (the
leaderboard takes one policy per run):

    base     reference                                   no-fix, b2ff
    zero     residual,base=reference,kind=zero           no-fix   (must equal base no-fix row for row)
    random   residual,base=reference,kind=random,seed=0  no-fix   (the same scale: perturbation, not learning)
    learned  residual,checkpoint=CKPT                    no-fix

then pairs them by (instance, draw) over the instances injected under every policy: each arm's success
over draws with a bootstrap interval over instances, and its paired difference to the base's no-fix. The
zero residual's rows are compared with the base's no-fix rows one by one (success and sim steps).
Appends to ``benchmarks/results/residual_rl.md`` with ``--publish``; also reports the training run's
``summary.json`` (budget, steps, hours) when ``--train`` points at it.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _publish import show  # noqa: E402

from b2ff_gym.jobs import load_done  # noqa: E402
from b2ff_policy import stats  # noqa: E402
from b2ff_policy.harness import EvalConfig  # noqa: E402
from b2ff_policy.leaderboard import ENTRY_CACHE, LeaderboardConfig, run_leaderboard  # noqa: E402
from b2ff_policy.runs import row_key  # noqa: E402

SUITE = "Object"


def arms(checkpoint: str | None, seed: int, scale: float | None) -> dict[str, tuple[str, tuple[str, ...]]]:
    at = "" if scale is None else f",scale={scale}"  # the random control at the learned residual's scale
    out = {
        "base": ("reference", ("no-fix", "b2ff")),
        "zero": ("residual,base=reference,kind=zero", ("no-fix",)),
        "random": (f"residual,base=reference,kind=random,seed={seed}{at}", ("no-fix",)),
    }
    if checkpoint:
        out["learned"] = (f"residual,checkpoint={checkpoint}", ("no-fix",))
    return out


def run(args: argparse.Namespace) -> dict[str, dict[tuple, dict]]:
    """Each arm's rows by (instance, rule, draw)."""
    rows = {}
    for name, (spec, rules) in arms(args.checkpoint, args.seed, args.scale).items():
        out = args.out / name
        cfg = LeaderboardConfig(
            policy=spec,
            suites=(SUITE,),
            split="test",
            n=args.n,
            eval=EvalConfig(rules=rules, draws=args.draws, entry_cache=ENTRY_CACHE),
            workers=args.workers,
            qualitative=0,
            out=out,
        )
        if not args.no_run:
            run_leaderboard(cfg)
        done = load_done(out / "episodes.jsonl", row_key).values()
        rows[name] = {(r["instance"], r["rule"], r["draw"]): r for r in done}
    return rows


def _pct(mean: float, lo: float, hi: float, signed: bool = False) -> str:
    f = "{:+.1f}" if signed else "{:.1f}"
    return f"{f.format(100 * mean)} [{f.format(100 * lo)}, {f.format(100 * hi)}]"


def table(rows: dict[str, dict[tuple, dict]], draws: int, train: dict | None) -> str:
    ids = sorted({k[0] for k in rows["base"]})
    # rated: injected under every arm (an uninjected instance tests no recovery)
    rated = [i for i in ids if all(r.get((i, "no-fix", 0), {}).get("injected") for r in rows.values())]
    cells = [("base", "no-fix"), ("base", "b2ff")] + [(a, "no-fix") for a in rows if a != "base"]

    def means(arm: str, rule: str) -> dict[str, float]:
        out = {}
        for i in rated:
            ok = [rows[arm][(i, rule, j)]["success"] for j in range(draws) if (i, rule, j) in rows[arm]]
            if len(ok) == draws:
                out[i] = float(np.mean(ok))
        return out

    base = means("base", "no-fix")
    lines = [
        f"Object `test`, {len(rated)} instances injected under every policy (of {len(ids)}), K = {draws} draws "
        "(draw 0 noise-free, draws 1.. with the board's action noise from the trigger on); success in points, "
        "95 % bootstrap over instances; differences paired by instance (each instance's mean over its draws).",
        "",
        "| arm | policy, rule | instances | success | − base no-fix |",
        "|---|---|---|---|---|",
    ]
    for arm, rule in cells:
        m = means(arm, rule)
        v = list(m.values())
        d = [m[i] - base[i] for i in m if i in base]
        diff = "—" if (arm, rule) == ("base", "no-fix") else _pct(np.mean(d), *stats.bootstrap_ci(d, seed=0), True)
        name = next(iter({r["policy"] for r in rows[arm].values()}))
        ci = _pct(np.mean(v), *stats.bootstrap_ci(v, seed=0))
        lines.append(f"| {arm} | `{name}`, {rule} | {len(v)} | {ci} | {diff} |")
    z = rows.get("zero", {})
    pairs = [(r, z[k]) for k, r in rows["base"].items() if k[1] == "no-fix" and k in z]
    same = sum((a["success"], a["sim_steps"]) == (b["success"], b["sim_steps"]) for a, b in pairs)
    lines += [
        "",
        f"Zero residual against the base's no-fix, row by row (success, sim steps): {same} of {len(pairs)} equal.",
    ]
    if train:
        f = train["final"]
        lines += [
            "",
            f"Training (`b2ff train-residual`): {train['sim_steps']:,} sim steps of a "
            f"{train['budget_sim_steps']:,} budget ({train['env_steps']:,} env steps, {train['episodes']:,} "
            f"episodes, {train['hours']:.2f} h on this machine; evaluation {train['eval_sim_steps']:,} sim steps "
            f"apart), {train['train_instances']} train instances; held-out curve ({train['heldout_instances']} "
            f"train instances): final {100 * f['heldout_success']:.1f}, the base's {100 * f['base_no_fix']:.1f}.",
        ]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default=None, help="the trained residual (b2ff train-residual's final/)")
    ap.add_argument("--train", type=Path, default=None, help="the training run's summary.json")
    ap.add_argument("--n", type=int, default=60, help="Object test instances (balanced over failure types)")
    ap.add_argument("--draws", type=int, default=3, help="K noise draws per instance")
    ap.add_argument("--seed", type=int, default=0, help="the random residual's seed")
    ap.add_argument("--scale", type=float, default=None, help="the random residual's scale (default: 0.2)")
    ap.add_argument("--workers", type=int, default=2, help="leaderboard workers")
    ap.add_argument("--out", type=Path, default=Path("runs/residual_board"), help="one leaderboard dir per arm")
    ap.add_argument("--no-run", action="store_true", help="report the finished boards without running")
    ap.add_argument("--note", default="", help="a line under the table")
    ap.add_argument("--publish", action="store_true", help="append to benchmarks/results/residual_rl.md")
    args = ap.parse_args()
    rows = run(args)
    train = json.loads(args.train.read_text()) if args.train else None
    text = table(rows, args.draws, train)
    if args.train:
        text += "\n\n" + curve_table(args.train.parent, args.publish)
    text += f"\n\n{args.note}" if args.note else ""
    show("residual_rl", text, args.publish)


def curve_table(run: Path, publish: bool) -> str:
    """The learning curve (``curve.csv``) as a table; with ``publish`` its PNG is copied beside the results."""
    import csv
    import shutil

    rows = list(csv.DictReader(open(run / "curve.csv")))
    lines = [
        "Learning curve (held-out train init states, draw 0, the deterministic actor; `curve.csv`):",
        "",
        "| env steps | sim steps | episodes | held-out success | base no-fix | wall (s) |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        ok, base = 100 * float(r["heldout_success"]), 100 * float(r["base_no_fix"])
        lines.append(
            f"| {r['env_steps']} | {r['sim_steps']} | {r['episodes']} | {ok:.1f} | {base:.1f} | {r['wall_s']} |"
        )
    if publish:
        tag = "" if run.parent.name == "residual" else f"_{run.parent.name}"  # one PNG per training run dir
        dest = Path(__file__).resolve().parent / "results" / f"residual_rl_curve{tag}.png"
        shutil.copyfile(run / "curve.png", dest)
        lines += ["", f"![learning curve]({dest.name})"]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
