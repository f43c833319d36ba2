"""Label runs and board runs that took more than a session, kept in the repository as compact shards, so
that a later session extends the same instances (more draws, more instances) instead of starting over.

    python benchmarks/label_shards.py pack   runs/labels/train_draws    # -> benchmarks/data/labels/train_draws/
    python benchmarks/label_shards.py unpack train_draws --to runs/labels/train_draws
    b2ff collect-labels --n 40 --draws 8 --out runs/labels/train_draws   # resumes: only what is missing runs

    python benchmarks/label_shards.py pack runs/table1/standard --kind boards --name table1_standard_strict
    python benchmarks/label_shards.py unpack table1_standard_strict --kind boards --to runs/table1/standard

A shard is the run's ``episodes.jsonl`` gzip-compressed, its ``oracle_*.hdf5`` label files (their arrays
are gzip-compressed inside), its ``labels.md`` / ``leaderboard.json`` and ``provenance.json``; a board shard
(``--kind boards``, ``benchmarks/data/boards/``) is a ``b2ff leaderboard`` run the same way. Rows repeat bit
for bit on the machine that made them (their ``machine`` field), not across machines: a run extended
elsewhere mixes machines, which draws average over. All shards together stay under 50 MB (checked on ``pack``).
"""

from __future__ import annotations

import argparse
import gzip
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent / "data"
KINDS = ("labels", "boards")  # benchmarks/data/<kind>/<shard>
LIMIT = 50 * 2**20  # all shards of every kind together
KEEP = ("oracle_*.hdf5", "labels.md", "labels.json", "leaderboard.json", "leaderboard.md", "provenance.json")


def _total() -> int:
    return sum(p.stat().st_size for k in KINDS for p in (ROOT / k).rglob("*") if p.is_file())


def pack(run: Path, name: str | None = None, kind: str = "labels") -> Path:
    """Copy ``run`` (a collect-labels or leaderboard out dir) into ``benchmarks/data/<kind>/<name>/``."""
    if not (run / "episodes.jsonl").exists():
        raise FileNotFoundError(f"{run} has no episodes.jsonl: not a collect-labels or leaderboard run")
    dest = ROOT / kind / (name or run.name)
    shutil.rmtree(dest, ignore_errors=True)
    dest.mkdir(parents=True)
    with open(run / "episodes.jsonl", "rb") as src, gzip.open(dest / "episodes.jsonl.gz", "wb", compresslevel=9) as g:
        shutil.copyfileobj(src, g)
    for pattern in KEEP:
        for p in sorted(run.glob(pattern)):
            shutil.copy2(p, dest / p.name)
    total = _total()
    if total > LIMIT:
        shutil.rmtree(dest)
        raise SystemExit(f"shards would hold {total / 2**20:.1f} MB, over {LIMIT / 2**20:.0f} MB: not packed")
    print(f"{dest}: {sum(p.stat().st_size for p in dest.iterdir()) / 2**20:.2f} MB (all shards {total / 2**20:.1f} MB)")
    return dest


def unpack(name: str, to: Path, kind: str = "labels") -> Path:
    """Restore shard ``name`` into ``to`` (refused if ``to`` already holds rows: resume there instead)."""
    data = ROOT / kind
    src = data / name
    if not src.is_dir():
        have = ", ".join(sorted(p.name for p in data.iterdir())) if data.exists() else "none"
        raise SystemExit(f"no {kind} shard {name!r} (have: {have})")
    if (to / "episodes.jsonl").exists():
        raise SystemExit(f"{to} already holds episodes.jsonl: resume there, or unpack elsewhere")
    to.mkdir(parents=True, exist_ok=True)
    with gzip.open(src / "episodes.jsonl.gz", "rb") as g, open(to / "episodes.jsonl", "wb") as dst:
        shutil.copyfileobj(g, dst)
    for p in sorted(src.iterdir()):
        if p.name != "episodes.jsonl.gz":
            shutil.copy2(p, to / p.name)
    print(f"{to}: restored from {src}")
    return to


def main(argv: list[str]) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    a = sub.add_parser("pack", help="a collect-labels (or leaderboard) out dir into benchmarks/data/<kind>/")
    a.add_argument("run", type=Path)
    a.add_argument("--name", default=None, help="shard name (default: the dir's name)")
    b = sub.add_parser("unpack", help="a shard into a collect-labels (or leaderboard) out dir")
    b.add_argument("name")
    b.add_argument("--to", type=Path, required=True)
    for x in (a, b):
        x.add_argument("--kind", choices=KINDS, default="labels", help="labels (default) or boards")
    args = p.parse_args(argv)
    if args.cmd == "pack":
        pack(args.run, args.name, args.kind)
    else:
        unpack(args.name, args.to, args.kind)


if __name__ == "__main__":
    main(sys.argv[1:])
