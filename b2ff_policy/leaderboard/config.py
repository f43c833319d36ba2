"""The leaderboard's config and presets, and which instances and suites a run takes (paper Sec. 4.2, App. E).

``LeaderboardConfig`` is ``b2ff leaderboard``'s command line (tyro); ``LEADERBOARD_PRESETS`` its named
defaults. ``balanced`` and ``per_suite_n`` pick the instances, ``default_suites`` the suites."""

from __future__ import annotations

import dataclasses
from collections import defaultdict
from pathlib import Path
from typing import Annotated, Any

import tyro

from b2ff_gym.instances import failure_of
from b2ff_gym.jobs import BACKENDS
from b2ff_gym.suites import SUITES
from b2ff_policy.board import TYPES
from b2ff_policy.harness import EvalConfig
from b2ff_policy.policies import PolicySpec, resolve_factory
from b2ff_policy.reference.policy import CHECKPOINTS

# where boards and label runs keep their recovery entries by default (b2ff_policy.entry_cache):
# shared between runs, since an entry's key says exactly which prefix it is
ENTRY_CACHE = "runs/entry_cache"


@dataclasses.dataclass(frozen=True)
class LeaderboardConfig:
    """Compare selection rules on held-out failure instances.

    The recovery protocol (paper Sec. 4.1) is set with --recovery.bank.size (M), --recovery.bank.offsets
    (Delta), --recovery.window (W) and --recovery.history (|H_f|).
    """

    # named defaults, which the other flags override: quick (12 test instances over the suites, a video
    # per suite) | full (every test instance, no videos) | regression (6 per suite, no videos). In Python:
    # LEADERBOARD_PRESETS[name]; this field only records which one a run started from
    preset: str = "quick"

    # suites to run: the reference policy on its shipped checkpoints has them all
    suites: Annotated[
        tuple[str, ...], tyro.conf.arg(help_behavior_hint="(default: the shipped suites for reference, else all four)")
    ] = ()
    # policy spec: TARGET[,KEY=VALUE...], TARGET a registered name, an entry point or module:factory;
    # "{suite}" in a value is the suite (b2ff_policy.policies), e.g. reference,checkpoint=runs/policy/{suite}
    policy: str = "reference"
    # instance split (test: held out; train: for choosing things; standard: the 50 standard init states
    # of every task, no failure: the standard-LIBERO column)
    split: str = "test"
    # instances per suite, balanced over failure types; 0: the whole split (150 on test);
    # None: quick, 12 in all split over the suites
    n: int | None = None
    # rules, trigger, seed, M, Delta, W; the recovery-entry cache on by default
    eval: Annotated[EvalConfig, tyro.conf.arg(name="")] = EvalConfig(entry_cache=ENTRY_CACHE)
    workers: int = 2  # processes, one env each
    backend: str = "process"  # process | ray
    qualitative: int = 1  # instances per suite shown as a bank filmstrip + MP4s (0: none)
    # with --draws K: run the candidate oracle in every draw (labels and the learnable ceiling over
    # draws: 5 branches a draw); off: the oracle on draw 0 only
    oracle_draws: bool = False
    # where the rows (episodes.jsonl, resumable), provenance.json, tables, plots and label files go
    out: Path = Path("runs/leaderboard")
    # resume into rows made with other physics (MuJoCo, robosuite, LIBERO, NumPy, Torch, CPU) or another
    # policy; provenance.json records every session and which fields mix
    allow_mixed: bool = False
    # with another --trigger (online, delayed): also run every rule under the controlled trigger, so the
    # board shows both (rows of the other trigger are named rule@trigger)
    controlled_rows: bool = True

    def validate(self) -> None:
        if self.preset not in LEADERBOARD_PRESETS:
            raise ValueError(f"preset {self.preset!r} is not one of {', '.join(LEADERBOARD_PRESETS)}")
        if self.backend not in BACKENDS:
            raise ValueError(f"backend {self.backend!r} is not one of {', '.join(BACKENDS)}")
        if self.n is not None and self.n < 0:
            raise ValueError(f"n must be >= 0, not {self.n}")
        self.eval.validate()
        resolve_factory(PolicySpec.parse(self.policy).target)


QUICK_TOTAL = 12  # the README main job: about 9 min on 2 cores with four suites

# ``b2ff leaderboard --preset NAME`` (other flags override the preset's values)
LEADERBOARD_PRESETS: dict[str, LeaderboardConfig] = {
    "quick": LeaderboardConfig(),  # the README main job: 12 test instances over the suites, 1 video per suite
    "full": LeaderboardConfig(preset="full", n=0, qualitative=0),  # every recoverable test instance (598)
    # the fixed quick board of benchmarks/board_regression.py: 6 instances per suite, no videos
    "regression": LeaderboardConfig(preset="regression", n=6, qualitative=0),
}


def per_suite_n(n: int | None, n_suites: int) -> int:
    """Instances per suite: ``n`` as given, or the quick default (QUICK_TOTAL split over the suites,
    rounded down to whole failure-type rounds, at least one round)."""
    if n is not None:
        return n
    rounds = max(1, QUICK_TOTAL // (len(TYPES) * max(1, n_suites)))
    return rounds * len(TYPES)


def balanced(insts: list[dict[str, Any]], n: int) -> list[dict[str, Any]]:
    """The first ``n`` recoverable instances round-robin over failure types (0: all of them). Split files
    are ordered by type, so a plain prefix would hold one type only."""
    usable = [i for i in insts if i.get("recoverable", True)]
    if n == 0 or n >= len(usable):
        return usable
    by_type: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for i in usable:
        by_type[failure_of(i)[0]].append(i)
    queues = [list(by_type[t]) for t in sorted(by_type)]
    out: list[dict[str, Any]] = []
    while len(out) < n:
        for q in queues:
            if q and len(out) < n:
                out.append(q.pop(0))
    return out


def default_suites(spec: PolicySpec) -> list[str]:
    """The reference policy on its shipped checkpoints: the suites that have one; any other policy: all."""
    if spec.target == "reference" and "checkpoint" not in dict(spec.kwargs):
        return [s for s in SUITES if (CHECKPOINTS / s / "config.json").exists()]
    return list(SUITES)
