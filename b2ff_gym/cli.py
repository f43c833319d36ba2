"""The ``b2ff`` command line (subcommands generated from frozen config dataclasses by tyro)."""

from __future__ import annotations

import json
from dataclasses import dataclass

import tyro

from b2ff_gym.demo import DemoConfig, run_demo
from b2ff_gym.demos import CollectConfig, RenderConfig
from b2ff_gym.recoverability import LabelConfig


@dataclass(frozen=True)
class MakeInstancesConfig:
    """Regenerate the committed held-out instance files (deterministic)."""

    seed: int = 20261213  # must stay the committed INSTANCE_SEED for the shipped files


def make_instances(cfg: MakeInstancesConfig) -> None:
    from b2ff_gym.instances import write_instances

    for path in write_instances(cfg.seed):
        print(f"wrote {path}")


COMMANDS: dict[str, type] = {
    "demo": DemoConfig,
    "make-instances": MakeInstancesConfig,
    "collect-demos": CollectConfig,
    "render-demos": RenderConfig,
    "label-instances": LabelConfig,
}


def dispatch(cmd: object) -> bool:
    """Run a parsed b2ff_gym command; False if ``cmd`` is not one of ``COMMANDS``."""
    if isinstance(cmd, DemoConfig):
        run_demo(cmd)
    elif isinstance(cmd, MakeInstancesConfig):
        make_instances(cmd)
    elif isinstance(cmd, CollectConfig):
        from b2ff_gym.demos import collect_demos

        collect_demos(cmd)
    elif isinstance(cmd, LabelConfig):
        from b2ff_gym.recoverability import label_instances

        print(json.dumps(label_instances(cmd), indent=1))
    elif isinstance(cmd, RenderConfig):
        from b2ff_gym.demos import render_demos

        render_demos(cmd)
    else:
        return False
    return True


def main() -> None:
    """The benchmark's commands only (``b2ff_policy.cli`` adds the method's; it is the ``b2ff`` script)."""
    dispatch(tyro.extras.subcommand_cli_from_dict(COMMANDS, prog="b2ff"))


if __name__ == "__main__":
    main()
