"""``b2ff collect-labels``: the selector's counterfactual recovery groups (paper App. D.3).

One group per *recovery context* (an instance whose trigger fired): o_f, H_f, C_f and their frozen
``encode`` features, each candidate's success when held for the W action-only chunks and then run
nominally (the candidate oracle's branches, shared-prefix), and the ``no-fix`` outcome of the same
context. It is the leaderboard run with the rules ``no-fix`` and ``oracle`` on a split (``train`` by
default; ``test`` for evaluation only), so it resumes, fingerprints the policy and runs on the same
pool and episode loop:

    b2ff collect-labels --policy reference --draws 2       # -> runs/labels/train
    b2ff select-selector                                  # reads runs/labels/train

Writes ``<out>/oracle_<suite>_<split>.hdf5`` (``b2ff_policy.oracle_data``: one group per context,
attrs with instance id, failure type and bin, policy fingerprint, ``no_fix_success``),
``<out>/episodes.jsonl``, ``<out>/provenance.json`` (``b2ff_policy.provenance``) and ``<out>/labels.md`` /
``labels.json`` (contexts and label mix per suite).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Annotated, Any

import tyro

from b2ff_policy.harness import EvalConfig
from b2ff_policy.leaderboard import ENTRY_CACHE, LeaderboardConfig, run_leaderboard
from b2ff_policy.oracle_data import label_mix, load_oracle_dataset
from b2ff_policy.provenance import LABELS_SCHEMA, schema_comment
from b2ff_policy.recovery import RecoveryConfig
from b2ff_policy.selector.ceiling import ceiling_markdown, label_ceiling

LABEL_RULES = ("no-fix", "oracle")


@dataclasses.dataclass(frozen=True)
class LabelsConfig:
    """Collect the selector's counterfactual labels (paper App. D.3): no-fix and every candidate per context
    (with --draws K, every candidate's outcome in every draw: soft labels). Next: b2ff select-selector (it
    reads --out by default)."""

    # suites to run: the reference policy on its shipped checkpoints has them all
    suites: Annotated[
        tuple[str, ...], tyro.conf.arg(help_behavior_hint="(default: the shipped suites for reference, else all four)")
    ] = ()
    # the policy whose labels these are (a spec, as for b2ff leaderboard); written into the label files,
    # and a selector made from them serves this policy only
    policy: str = "reference"
    # instance split: train (for choosing selectors; the default) | test (evaluation only)
    split: str = "train"
    n: int = 0  # instances per suite, balanced over failure types; 0: every instance of the split
    # K runs per context: draw 0 without noise, draws j > 0 with N(0, sigma^2) action noise from the
    # trigger's decision point (every candidate's success rate over K: soft labels)
    draws: int = 1
    draw_sigma: float = 1e-3  # sigma of that noise
    seed: int = 0  # the policy's seed and, with the instance id, the rules' rng
    recovery: RecoveryConfig = RecoveryConfig()  # M, Delta, W, history (paper Sec. 4.1)
    # exact (bitwise LIBERO's) | split (one forward per substep, ~2x faster: README "Physics")
    physics: str = "exact"
    # start (the whole episode in --physics) | trigger (the prefix exact, every branch in --physics)
    physics_from: str = "start"
    # the recovery-entry cache's directory (a rerun of an instance branches from its stored entry; None: off)
    entry_cache: str | None = ENTRY_CACHE
    workers: int = 2  # processes, one env each
    backend: str = "process"  # process | ray
    # where the label files (oracle_<suite>_<split>.hdf5), rows (episodes.jsonl, resumable),
    # provenance.json and labels.md go
    out: Path = Path("runs/labels/train")
    # resume into rows made with other physics or another policy (provenance.json records the mix)
    allow_mixed: bool = False

    def board(self) -> LeaderboardConfig:
        """The leaderboard run that collects these labels: the rules no-fix and oracle (in every draw)."""
        return LeaderboardConfig(
            suites=self.suites,
            policy=self.policy,
            split=self.split,
            n=self.n,
            eval=EvalConfig(
                rules=LABEL_RULES,
                recovery=self.recovery,
                seed=self.seed,
                draws=self.draws,
                draw_sigma=self.draw_sigma,
                physics=self.physics,
                physics_from=self.physics_from,
                entry_cache=self.entry_cache,
            ),
            workers=self.workers,
            backend=self.backend,
            qualitative=0,
            oracle_draws=True,
            out=self.out,
            allow_mixed=self.allow_mixed,
        )


def collect_labels(cfg: LabelsConfig | LeaderboardConfig) -> dict[str, Any]:
    """Run (or resume) the label board and write the per-suite label report; returns it. A
    ``LeaderboardConfig`` gives the board in full (its rules must hold no-fix and oracle)."""
    board = cfg.board() if isinstance(cfg, LabelsConfig) else cfg
    missing = [r for r in LABEL_RULES if r not in board.eval.rule_names()]
    if missing:
        raise ValueError(f"labels need the rules {', '.join(LABEL_RULES)}; --rules lacks {', '.join(missing)}")
    summary = run_leaderboard(board)
    report: dict[str, Any] = {
        "schema": LABELS_SCHEMA,
        "split": board.split,
        "policies": summary["policies"],
        "suites": {},
    }
    for s in summary["suites"]:
        path = board.out / f"oracle_{s}_{board.split}.hdf5"
        samples = load_oracle_dataset(path) if path.exists() else []
        ids = {x["attrs"]["instance"] for x in samples}
        nofix = [bool(x["attrs"]["no_fix_success"]) for x in samples if x["attrs"].get("no_fix_success") != ""]
        report["suites"][s] = {
            "instances": summary["instances"][s],
            "contexts": len(samples),  # the trigger fired, C_f is not empty
            "trigger_fired": len(ids) / summary["instances"][s] if summary["instances"][s] else 0.0,
            "label_mix": label_mix(samples),
            "no_fix_success": sum(nofix) / len(nofix) if nofix else None,
            "candidates_per_context": sum(len(x["labels"]) for x in samples) / len(samples) if samples else 0.0,
            "file": str(path),
        }
    files = [Path(r["file"]) for r in report["suites"].values() if Path(r["file"]).exists()]
    if board.eval.draws > 1 and files:  # how much of the oracle's headroom is real (over the draws)
        report["ceiling"] = label_ceiling(files)
    (board.out / "labels.json").write_text(json.dumps(report, indent=1) + "\n")
    text = _markdown(report)
    if "ceiling" in report:
        text += "\n" + ceiling_markdown(report["ceiling"], title=f"## Over {board.eval.draws} draws")
    (board.out / "labels.md").write_text(text)
    print(text)
    return report


def _markdown(report: dict[str, Any]) -> str:
    lines = [
        schema_comment(LABELS_SCHEMA),
        f"# Counterfactual recovery labels — `{report['split']}` split",
        "",
        "| suite | instances | contexts (trigger fired) | all-fail | all-success | mixed | no-fix success | |C_f| |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for s, r in report["suites"].items():
        m = r["label_mix"]
        nf = "-" if r["no_fix_success"] is None else f"{100 * r['no_fix_success']:.1f}%"
        lines.append(
            f"| {s} | {r['instances']} | {r['contexts']} ({100 * r['trigger_fired']:.0f}%) | {m['all-fail']} | "
            f"{m['all-success']} | {m['mixed']} | {nf} | {r['candidates_per_context']:.2f} |"
        )
    return "\n".join(lines) + "\n"
