"""The ``b2ff`` command table (benchmark + method commands): every entry is a frozen config and an
importable function; presets are configs of their command."""

from __future__ import annotations

import dataclasses
import importlib

from b2ff_policy.cli import COMMANDS, PRESETS


def test_every_b2ff_command_names_an_importable_function():
    for name, (cls, target) in COMMANDS.items():
        module, _, fn = target.partition(":")
        assert callable(getattr(importlib.import_module(module), fn)), name
        assert dataclasses.is_dataclass(cls) and cls.__dataclass_params__.frozen, name
    for name, presets in PRESETS.items():
        assert all(type(p) is COMMANDS[name][0] for p in presets.values())


def test_the_command_line_imports_no_torch():
    import subprocess
    import sys

    code = "import sys, b2ff_policy.cli; assert 'torch' not in sys.modules, 'torch imported'"
    subprocess.run([sys.executable, "-c", code], check=True)
