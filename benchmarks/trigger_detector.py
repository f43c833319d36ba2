"""The online trigger as a failure detector (paper App. B.2): detection rate, delay and triggers before the
injection on ``test``, false triggers on nominal episodes from the standard init states, per metric and
for each suite's OR set, per failure type; ROC and AUC per metric from the logged per-chunk values.

    python benchmarks/trigger_detector.py --n 30 --n-init 10 [--calibration DIR] [--publish]

Runs (resumably; each an existing command, reusable with --test-run / --standard-run):

    b2ff leaderboard --split test --n N --rules no-fix --trigger online --out <out>/test
    b2ff leaderboard --split standard --n <n-init x tasks> --rules no-fix --trigger online --out <out>/standard

and reads their ``no-fix@online`` rows (the nominal continuation, every metric's value after each chunk).
``--publish`` appends the table to ``benchmarks/results/trigger_detector.md`` and writes the ROC PNG
beside it (``trigger_detector_roc.png``).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import tyro
from _board_run import run_board  # benchmarks/_board_run.py
from _publish import RESULTS, show  # benchmarks/_publish.py

ROLE = "no-fix@online"


@dataclasses.dataclass(frozen=True)
class Args:
    suites: tuple[str, ...] = ("Object", "Spatial", "Goal", "Long")
    n: int = 30  # test instances per suite (balanced over failure types)
    n_init: int = 10  # standard init states per task (nominal episodes: false triggers)
    policy: str = "reference"
    calibration: str | None = None  # a b2ff calibrate-trigger dir (default: the shipped one)
    workers: int = 2
    out: Path = Path("runs/trigger_detector")
    test_run: Path | None = None  # reuse this board dir for the injected episodes (else <out>/test)
    standard_run: Path | None = None  # reuse this board dir for the nominal episodes (else <out>/standard)
    run: bool = True  # --no-run: read the board dirs as they are
    publish: bool = False


def _board(args: Args, split: str, n: int, out: Path) -> None:
    flags = ["--split", split, "--n", str(n), "--suites", *args.suites, "--policy", args.policy]
    run_board(
        [*flags, "--rules", "no-fix", "--trigger", "online"], out, workers=args.workers, calibration=args.calibration
    )


def _rows(run: Path, suite: str, injected: bool) -> list[dict]:
    rows = [json.loads(x) for x in (run / "episodes.jsonl").read_text().splitlines() if x.strip()]
    keep = [r for r in rows if r["rule"] == ROLE and r["suite"] == suite and int(r.get("draw", 0)) == 0]
    return [r for r in keep if bool(r["injected"]) == injected and not r.get("error")]


def _pct(x: float) -> str:
    return "-" if x != x else f"{100 * x:.1f}"


def main(args: Args) -> None:
    from b2ff_gym.suites import get_suite, num_tasks
    from b2ff_policy.board import TYPE_SHORT, TYPES
    from b2ff_policy.online.calibration import SHIPPED, calibration_sha, load
    from b2ff_policy.online.detector import OR, suite_detector

    suites = [get_suite(s).name for s in args.suites]
    test_run, std_run = args.test_run or args.out / "test", args.standard_run or args.out / "standard"
    if args.run:
        _board(args, "test", args.n, test_run)
        _board(args, "standard", args.n_init * max(num_tasks(s) for s in suites), std_run)
    where = Path(args.calibration) if args.calibration else SHIPPED
    head = ["suite", "metric", "threshold", *(f"det. {TYPE_SHORT[t]}" for t in TYPES), "det. all"]
    head += ["before inj.", "delay (med / mean)", "nominal false", "AUC"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    result: dict = {}
    for s in suites:
        cal = load(where, s)
        inj, nom = _rows(test_run, s, True), _rows(std_run, s, False)
        det = suite_detector(inj, nom, cal.enabled, cal.thresholds, TYPES)
        result[s] = {"enabled": cal.enabled, "injected": len(inj), "nominal": len(nom), "metrics": det}
        for name, d in det.items():
            pt = d["per_type"]
            label = (
                f"**{OR}: {' ∨ '.join(cal.enabled)}**"
                if name == OR
                else (f"{name} (on)" if name in cal.enabled else name)
            )
            cells = [s, label, "1 (each)" if name == OR else f"{d['threshold']:.3g}"]
            cells += [_pct(pt[t]["detected"]) for t in (*TYPES, "all")]
            cells += [_pct(pt["all"]["early"]), f"{pt['all']['delay_median']:.1f} / {pt['all']['delay_mean']:.2f}"]
            cells += [_pct(d["false_trigger_share"]), f"{d['auc']:.3f}"]
            lines.append("| " + " | ".join(cells) + " |")
    png = _plot(result, args.out / "trigger_detector_roc.png")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "trigger_detector.json").write_text(json.dumps(result, indent=1, default=float) + "\n")
    n_inj = ", ".join(f"{s} {result[s]['injected']}" for s in suites)
    n_nom = ", ".join(f"{s} {result[s]['nominal']}" for s in suites)
    md = "\n".join(
        [
            f"Calibration `{_shown(where)}` ({calibration_sha(where)}); policy `{args.policy}`. Injected `test` "
            f"episodes (no-fix continuation, draw 0): {n_inj}; nominal episodes (standard init states): {n_nom}.",
            "",
            *lines,
            "",
            "*det.*: share of injected episodes whose first crossing comes at or after the injection's chunk "
            "(a crossing before it spends the one window: not detected, counted in *before inj.*); *delay*: "
            "decision chunks from the injection's chunk to the crossing (0 = the controlled trigger's point); "
            "*nominal false*: share of nominal episodes with any crossing; *AUC*: area under the upper "
            "envelope of detection against nominal false triggers over a threshold sweep of the logged "
            "values. (on): in the suite's OR set (App. B.2). One draw per episode.",
        ]
    )
    show("trigger_detector", md, args.publish)
    if args.publish:
        import shutil

        shutil.copy(png, RESULTS / "trigger_detector_roc.png")
        print(f"wrote {RESULTS / 'trigger_detector_roc.png'}")


def _shown(path: Path) -> str:
    """A path inside the repository relative to it (the shipped calibration), any other as it is."""
    root = Path(__file__).resolve().parent.parent
    try:
        return str(path.resolve().relative_to(root))
    except ValueError:
        return str(path)


def _plot(result: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(result), figsize=(4.2 * len(result), 4), squeeze=False)
    for ax, (s, r) in zip(axes[0], result.items(), strict=True):
        for name, d in r["metrics"].items():
            f, t = np.asarray(d["roc"]["fpr"]), np.asarray(d["roc"]["tpr"])
            ax.plot(f, t, lw=2.5 if name == "OR" else 1.2, label=f"{name} ({d['auc']:.2f})")
            ax.plot(
                [d["false_trigger_share"]],
                [d["per_type"]["all"]["detected"]],
                "o",
                ms=4,
                color=ax.lines[-1].get_color(),
            )
        ax.plot([0, 1], [0, 1], ":", color="grey", lw=0.8)
        ax.set(title=f"{s}", xlabel="nominal episodes with a false trigger", xlim=(0, 1), ylim=(0, 1))
        ax.set_ylabel("injected episodes detected after the injection")
        ax.legend(fontsize=7, loc="lower right")
    fig.suptitle("Online trigger as a detector: ROC per metric (dot: calibrated threshold)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


if __name__ == "__main__":
    main(tyro.cli(Args))
