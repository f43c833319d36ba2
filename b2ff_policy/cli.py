"""The ``b2ff`` command line: the benchmark's commands (``b2ff_gym.cli``) plus the method's.

The method's commands import torch lazily, so ``b2ff demo`` and the other benchmark commands work in
an install without it.
"""

from __future__ import annotations

import tyro

from b2ff_gym.cli import COMMANDS, dispatch
from b2ff_policy.display import ShowBankConfig
from b2ff_policy.leaderboard import LeaderboardConfig
from b2ff_policy.reference.dagger import DaggerConfig, TakeoverConfig
from b2ff_policy.reference.train import TrainConfig


def main() -> None:
    commands = {
        **COMMANDS,
        "train-policy": TrainConfig,
        "collect-takeovers": TakeoverConfig,
        "dagger": DaggerConfig,
        "show-bank": ShowBankConfig,
        "leaderboard": LeaderboardConfig,
    }
    cmd = tyro.extras.subcommand_cli_from_dict(commands, prog="b2ff")
    if dispatch(cmd):
        return
    if isinstance(cmd, TrainConfig):
        from b2ff_policy.reference.train import train_policy

        train_policy(cmd)
    elif isinstance(cmd, TakeoverConfig):
        from b2ff_policy.reference.dagger import collect_takeovers

        collect_takeovers(cmd)
    elif isinstance(cmd, DaggerConfig):
        from b2ff_policy.reference.dagger import run_dagger

        run_dagger(cmd)
    elif isinstance(cmd, LeaderboardConfig):
        from b2ff_policy.leaderboard import run_leaderboard

        run_leaderboard(cmd)
    elif isinstance(cmd, ShowBankConfig):
        from b2ff_policy.display import show_bank

        show_bank(cmd)


if __name__ == "__main__":
    main()
