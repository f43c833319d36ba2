"""Results a person can open: a benchmark's table appended to ``benchmarks/results/<name>.md``.

    from _publish import publish            # in a script run as ``python benchmarks/<script>.py``
    publish("policy_success", table, sys.argv)

Each call appends one section headed by the date and the exact command that produced it,

    ## 2026-12-16 10:35: `python benchmarks/policy_success.py --suites Goal`

so a results file is the history of a measurement, newest last; the README links to these files.
``show(name, table, args.publish)`` prints the table and publishes it when asked.
"""

from __future__ import annotations

import datetime
import sys
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


def publish(name: str, markdown: str, argv: list[str], results: Path = RESULTS) -> Path:
    """Append ``markdown`` under ``## <YYYY-MM-DD HH:MM>: `python <argv>` `` to ``<results>/<name>.md``."""
    stamp = datetime.datetime.now().strftime("%Y-%m-%d %H:%M")
    path = results / f"{name}.md"
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a") as f:
        f.write(f"\n## {stamp}: `{' '.join(['python', *argv])}`\n\n{markdown.rstrip()}\n")
    return path


def show(name: str, markdown: str, publish_it: bool, argv: list[str] | None = None) -> None:
    """Print ``markdown``; with ``publish_it``, also append it to ``benchmarks/results/<name>.md``."""
    print(markdown)
    if publish_it:
        print(f"appended to {publish(name, markdown, sys.argv if argv is None else argv)}")
