"""The command table: a command's config is parsed and handed to its function; --preset names defaults
that flags override; an unknown preset is a clear error."""

from __future__ import annotations

import dataclasses

import pytest

from b2ff_gym.cli import COMMANDS, run_cli

CALLS: list[object] = []


@dataclasses.dataclass(frozen=True)
class ToyConfig:
    """A toy command."""

    n: int = 1  # how many
    name: str = "a"  # what


def toy(cfg: ToyConfig) -> str:
    CALLS.append(cfg)
    return cfg.name * cfg.n


TABLE = {"toy": (ToyConfig, f"{__name__}:toy"), "other": (COMMANDS["make-instances"][0], "unused:never")}
PRESETS = {"toy": {"big": ToyConfig(n=5, name="b")}}


def test_a_command_runs_its_function_with_its_config():
    assert run_cli(TABLE, PRESETS, ["toy", "--n", "3"]) == "aaa"
    assert CALLS[-1] == ToyConfig(n=3)


def test_a_preset_gives_the_defaults_and_flags_override_it():
    assert run_cli(TABLE, PRESETS, ["toy", "--preset", "big"]) == "bbbbb"
    assert run_cli(TABLE, PRESETS, ["toy", "--preset=big", "--n", "2"]) == "bb"
    with pytest.raises(SystemExit, match="preset 'bgi' is not one of big \\(did you mean 'big'\\?\\)"):
        run_cli(TABLE, PRESETS, ["toy", "--preset", "bgi"])


def test_importing_the_env_prints_no_robosuite_macro_warnings():
    import subprocess
    import sys

    code = "import b2ff_gym.env, robosuite, logging; logging.getLogger('robosuite_logs').warning('still on')"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    out = r.stdout + r.stderr
    assert "private macro file" not in out and "still on" in out  # other robosuite records still print
