"""The ``b2ff`` command line: the benchmark's commands (``b2ff_gym.cli``) plus the method's.

The method's commands import torch lazily, so ``b2ff demo`` and the other benchmark commands work in
an install without it.
"""

from __future__ import annotations

import tyro

from b2ff_gym.cli import COMMANDS, dispatch
from b2ff_policy.reference.train import TrainConfig


def main() -> None:
    cmd = tyro.extras.subcommand_cli_from_dict({**COMMANDS, "train-policy": TrainConfig}, prog="b2ff")
    if dispatch(cmd):
        return
    if isinstance(cmd, TrainConfig):
        from b2ff_policy.reference.train import train_policy

        train_policy(cmd)


if __name__ == "__main__":
    main()
