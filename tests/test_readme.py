"""The README is a user document: at most 250 lines, links that resolve, no internal issue numbers, no
machine paths; the docs and the results index link only files that exist."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), ROOT / "benchmarks/results/README.md"]


@pytest.mark.parametrize("path", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_links_resolve_and_no_machine_paths(path):
    text = path.read_text()
    missing = [
        m.group(1)
        for m in re.finditer(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", text)
        if not m.group(1).startswith("http") and not (path.parent / m.group(1)).exists()
    ]
    assert not missing, f"{path.name} links files that do not exist: {missing}"
    assert not re.search(r"(/work/|/tmp/|/home/)", text), f"{path.name} names a machine path"


def test_the_readme_is_short_and_names_no_issue_numbers():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 250
    assert not re.search(r"\b[Ii]ssue \d+", text)
    assert '.venv/bin/python -m pytest -m "not slow or ci_slow"' in text  # the test command CI runs
