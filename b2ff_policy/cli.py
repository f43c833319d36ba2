"""The ``b2ff`` command line: the benchmark's commands (``b2ff_gym.cli``) plus the method's, one table.

The method's commands import torch lazily, so ``b2ff demo`` and the other benchmark commands work in
an install without it. ``b2ff leaderboard --preset full`` starts from a named preset (``PRESETS``).
"""

from __future__ import annotations

from collections.abc import Sequence

from b2ff_gym.cli import COMMANDS as GYM_COMMANDS
from b2ff_gym.cli import PRESETS as GYM_PRESETS
from b2ff_gym.cli import Command, run_cli
from b2ff_policy.display import ShowBankConfig
from b2ff_policy.leaderboard import LEADERBOARD_PRESETS, LeaderboardConfig
from b2ff_policy.online.collect import CalibrateTriggerConfig
from b2ff_policy.reference.dagger import DaggerConfig
from b2ff_policy.reference.takeovers import TakeoverConfig
from b2ff_policy.reference.train import TrainConfig
from b2ff_policy.remote.server import ServeConfig
from b2ff_policy.rl.train import ResidualTrainConfig
from b2ff_policy.selector.cv import SelectConfig
from b2ff_policy.selector.labels import LabelsConfig
from b2ff_policy.selector.train import SelectorTrainConfig
from b2ff_policy.trace import TraceSummaryConfig

COMMANDS: dict[str, Command] = {
    **GYM_COMMANDS,
    "train-policy": (TrainConfig, "b2ff_policy.reference.train:train_policy"),
    "collect-takeovers": (TakeoverConfig, "b2ff_policy.reference.takeovers:collect_takeovers"),
    "dagger": (DaggerConfig, "b2ff_policy.reference.dagger:run_dagger"),
    "show-bank": (ShowBankConfig, "b2ff_policy.display:show_bank"),
    "leaderboard": (LeaderboardConfig, "b2ff_policy.leaderboard:run_leaderboard"),
    "collect-labels": (LabelsConfig, "b2ff_policy.selector.labels:collect_labels"),
    "train-selector": (SelectorTrainConfig, "b2ff_policy.selector.train:train_selector"),
    "select-selector": (SelectConfig, "b2ff_policy.selector.cv:select_selector"),
    "calibrate-trigger": (CalibrateTriggerConfig, "b2ff_policy.online.collect:calibrate_trigger"),
    "train-residual": (ResidualTrainConfig, "b2ff_policy.rl.train:train_residual"),
    "serve": (ServeConfig, "b2ff_policy.remote.server:serve"),
    "trace-summary": (TraceSummaryConfig, "b2ff_policy.trace:trace_summary"),
}
PRESETS = {**GYM_PRESETS, "leaderboard": LEADERBOARD_PRESETS}


def main(argv: Sequence[str] | None = None) -> None:
    run_cli(COMMANDS, PRESETS, argv)


if __name__ == "__main__":
    main()
