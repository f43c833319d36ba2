"""The ``b2ff`` command line: one table of ``{name: (Config, "module:function")}``, subcommands generated
from the frozen config dataclasses by tyro, named presets with ``--preset NAME``.

The functions are imported only when their command runs, so ``b2ff demo`` needs neither torch nor the
method's modules; ``b2ff_policy.cli`` adds the method's commands to this table.
"""

from __future__ import annotations

import difflib
import importlib
import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import tyro

from b2ff_gym.demo import DemoConfig
from b2ff_gym.demos import CollectConfig, RenderConfig
from b2ff_gym.instances import write_instances
from b2ff_gym.recoverability import LabelConfig, label_instances


@dataclass(frozen=True)
class MakeInstancesConfig:
    """Regenerate the committed held-out instance files (deterministic)."""

    seed: int = 20261213  # must stay the committed INSTANCE_SEED for the shipped files


def make_instances(cfg: MakeInstancesConfig) -> None:

    for path in write_instances(cfg.seed):
        print(f"wrote {path}")


def label_and_print(cfg: LabelConfig) -> None:

    print(json.dumps(label_instances(cfg), indent=1))


Command = tuple[type, str]  # (frozen config dataclass, "module:function" that runs it)

COMMANDS: dict[str, Command] = {
    "demo": (DemoConfig, "b2ff_gym.demo:run_demo"),
    "make-instances": (MakeInstancesConfig, "b2ff_gym.cli:make_instances"),
    "collect-demos": (CollectConfig, "b2ff_gym.demos:collect_demos"),
    "render-demos": (RenderConfig, "b2ff_gym.demos:render_demos"),
    "label-instances": (LabelConfig, "b2ff_gym.cli:label_and_print"),
}
PRESETS: dict[str, dict[str, Any]] = {}  # command -> preset name -> config instance (flags override it)


def _function(target: str) -> Any:
    module, _, name = target.partition(":")
    return getattr(importlib.import_module(module), name)


def _split_preset(argv: list[str], presets: dict[str, dict[str, Any]]) -> tuple[list[str], str, Any]:
    """(argv without ``--preset NAME``, the command, its preset config) if argv names a preset, else
    (argv, "", None)."""
    for i, a in enumerate(argv):
        if a != "--preset" and not a.startswith("--preset="):
            continue
        value, drop = (argv[i + 1] if i + 1 < len(argv) else "", 2) if a == "--preset" else (a.partition("=")[2], 1)
        cmd = argv[0] if argv and argv[0] in presets else ""
        known = presets.get(cmd, {})
        if value not in known:
            close = difflib.get_close_matches(value, list(known), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise SystemExit(f"b2ff {cmd}: preset {value!r} is not one of {', '.join(known) or 'none'}{hint}")
        return argv[:i] + argv[i + drop :], cmd, known[value]
    return argv, "", None


def run_cli(
    commands: dict[str, Command],
    presets: dict[str, dict[str, Any]],
    argv: Sequence[str] | None = None,
    prog: str = "b2ff",
) -> Any:
    """Parse ``argv`` into one command's config and run the command's function with it. With
    ``--preset NAME`` the command's named preset gives the defaults, which its other flags override."""
    args, cmd, preset = _split_preset(list(sys.argv[1:] if argv is None else argv), presets)
    if preset is not None:
        cfg = tyro.cli(commands[cmd][0], default=preset, args=args[1:], prog=f"{prog} {cmd}")
    else:
        cfg = tyro.extras.subcommand_cli_from_dict({n: c for n, (c, _) in commands.items()}, prog=prog, args=args)
    by_type = {cls: target for cls, target in commands.values()}
    return _function(by_type[type(cfg)])(cfg)


def main(argv: Sequence[str] | None = None) -> None:
    """The benchmark's commands only (``b2ff_policy.cli`` adds the method's; it is the ``b2ff`` script)."""
    run_cli(COMMANDS, PRESETS, argv)


if __name__ == "__main__":
    main()
