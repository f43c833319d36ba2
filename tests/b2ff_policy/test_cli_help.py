"""Every command's ``--help``: each option has help of its own, no "(default: )", no internal issue numbers;
the leaderboard lists ``--preset``; collect-labels shows only the flags it uses."""

from __future__ import annotations

import collections
import re

import pytest
import tyro

from b2ff_policy.cli import COMMANDS, PRESETS


def _help(cls: type, name: str, capfd: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch) -> str:
    monkeypatch.setenv("COLUMNS", "90")  # one column of boxes: an option's help lines follow it
    with pytest.raises(SystemExit):
        tyro.cli(cls, args=["--help"], prog=f"b2ff {name}")
    return capfd.readouterr().out


def _options(text: str) -> dict[str, str]:
    """--flag -> its help text (wrapped lines joined), from tyro's boxes."""
    opts: dict[str, str] = {}
    cur = None
    for raw in text.splitlines():
        line = raw.rstrip().removesuffix("│").rstrip()
        m = re.match(r"│ (--[\w.-]+)(.*)$", line)
        if m:
            cur = m.group(1)
            parts = re.split(r"\s{2,}", m.group(2).strip(), maxsplit=1)
            opts[cur] = parts[1] if len(parts) > 1 else ""
        elif cur and re.match(r"│\s{3,}\S", line):
            opts[cur] += " " + line.strip("│ ")
        else:
            cur = None
    return opts


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_every_option_has_help_of_its_own(name, capfd, monkeypatch):
    opts = _options(_help(COMMANDS[name][0], name, capfd, monkeypatch))
    assert opts, f"no options parsed from b2ff {name} --help"
    same = collections.defaultdict(list)
    for flag, text in opts.items():
        assert "(default: )" not in text, f"{name} {flag}: {text}"
        assert not re.search(r"\bissue \d+", text), f"{name} {flag}: {text}"
        body = re.sub(r"\(default: [^)]*\)", "", text).strip()
        assert body, f"b2ff {name} {flag} has no help text"
        group = flag.rpartition(".")[0]  # --warm.batch and --fine.batch may say the same
        same[(group, body)].append(flag)
    repeated = {k: v for k, v in same.items() if len(v) > 1}
    assert not repeated, f"b2ff {name}: options sharing one help text: {repeated}"


def test_the_leaderboard_lists_its_presets_and_collect_labels_only_its_flags(capfd, monkeypatch):
    board = _options(_help(COMMANDS["leaderboard"][0], "leaderboard", capfd, monkeypatch))
    assert all(p in board["--preset"] for p in PRESETS["leaderboard"])
    labels = _options(_help(COMMANDS["collect-labels"][0], "collect-labels", capfd, monkeypatch))
    assert "(default: train)" in labels["--split"] and "(default: runs/labels/train)" in labels["--out"]
    for flag in ("--rules", "--selector", "--qualitative", "--trigger", "--preset", "--oracle-draws"):
        assert flag in board and flag not in labels


def test_a_preset_is_recorded_and_unknown_ones_refused(monkeypatch):
    from b2ff_gym.cli import _split_preset

    args, cmd, cfg = _split_preset(["leaderboard", "--preset", "full", "--n", "3"], PRESETS)
    assert (args, cmd, cfg.preset, cfg.n) == (["leaderboard", "--n", "3"], "leaderboard", "full", 0)
    with pytest.raises(SystemExit, match="did you mean 'full'"):
        _split_preset(["leaderboard", "--preset=ful"], PRESETS)
