"""Where a run directory's rows came from: ``provenance.json``, one record per session that wrote rows.

A session records the b2ff version (and git commit when the package is a checkout), the versions that
move LIBERO results (MuJoCo, robosuite, LIBERO, NumPy, Torch), the machine (``runs.machine``: rows
repeat bit for bit on one machine only), the policy spec with each suite's fingerprint, the selector
fingerprints, a hash of each committed instance file the run uses and the command line. Rows keep their
own per-row fingerprints (``policy_sha``, ``selector_sha``, ``machine``); this file is the run-level
record. ``check_resume`` refuses to add rows made under other physics, numerics, policy or instances to
a directory unless the caller allows a mixed board, which the file then says (``"mixed"``).
"""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from b2ff_gym.instances import instance_path
from b2ff_policy.runs import machine

PROVENANCE_SCHEMA = "b2ff-provenance/1"
LEADERBOARD_SCHEMA = "b2ff-leaderboard/1"  # leaderboard.json "schema" / the first line of leaderboard.md
LABELS_SCHEMA = "b2ff-labels/1"  # labels.json "schema" / the first line of labels.md
FILE = "provenance.json"

# import names whose versions are recorded (the distribution is looked up: ``libero`` ships in another)
PACKAGES = ("mujoco", "robosuite", "libero", "numpy", "torch", "gymnasium")
# what a resumed session must share with every earlier one, unless mixing is allowed: the simulator
# and the numerics under it (MuJoCo and Torch dispatch to CPU-specific kernels), the policy, the instances
COMPARED_VERSIONS = ("mujoco", "robosuite", "libero", "numpy", "torch")
COMPARED_MACHINE = ("cpu", "simd")


def schema_comment(schema: str) -> str:
    """The first line of a markdown results file: invisible when rendered, read by tools."""
    return f"<!-- schema: {schema} -->"


def without_schema_comment(text: str) -> str:
    """A markdown results file without its schema line, to quote it elsewhere."""
    first, _, rest = text.partition("\n")
    return rest if first.startswith("<!-- schema: ") else text


@functools.cache
def _distributions() -> dict[str, list[str]]:
    return importlib.metadata.packages_distributions()


def _version(module: str) -> str | None:
    """The installed version of the distribution that provides import name ``module`` (None: absent)."""
    for dist in [*_distributions().get(module, []), module]:
        try:
            return importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            continue
    return None


def versions() -> dict[str, str | None]:
    """Python's and each of ``PACKAGES``' version."""
    return {"python": sys.version.split()[0], **{m: _version(m) for m in PACKAGES}}


@functools.cache
def git_commit() -> dict[str, Any] | None:
    """The checkout's commit and whether tracked files were edited since, when this package is tracked
    in a git checkout (an install into site-packages is not: None)."""
    here = Path(__file__).resolve().parent

    def git(*args: str) -> str:
        return subprocess.run(
            ["git", *args], cwd=here, capture_output=True, text=True, check=True, timeout=10
        ).stdout.strip()

    try:
        git("ls-files", "--error-unmatch", "__init__.py")  # tracked here: not a venv inside a repo
        return {"commit": git("rev-parse", "HEAD"), "dirty": bool(git("status", "--porcelain", "--untracked-files=no"))}
    except (OSError, subprocess.SubprocessError):
        return None


def instance_hashes(suites: list[str], split: str) -> dict[str, str]:
    """SHA-256 of each committed instance file (``b2ff_gym/data/instances``) of ``suites`` on ``split``:
    row ids name instances, so regenerated files under the same ids are other instances."""
    out = {}
    for s in suites:
        path = instance_path(s, split)
        out[path.name] = hashlib.sha256(path.read_bytes()).hexdigest() if path.exists() else None
    return out


def provenance(
    policy: str,
    split: str,
    physics: dict[str, str],
    suites: list[str],
    *,
    policies: dict[str, dict[str, Any]] | None = None,
    selectors: dict[str, dict[str, str]] | None = None,
) -> dict[str, Any]:
    """This session's record for a board of policy spec ``policy`` on ``split`` of ``suites``, with
    ``physics`` ({"physics": mode, "from": where}).

    ``policies``: suite -> policy fingerprint (``policies.fingerprint``), as far as known now (the workers
    make the policies; ``finish`` adds what their rows carry). ``selectors``: rule -> suite -> sha."""
    return {
        "b2ff": {"version": _version("b2ff"), "git": git_commit()},
        "versions": versions(),
        "machine": dict(machine()),
        "policy": str(policy),
        "policies": dict(policies or {}),
        "selectors": dict(selectors or {}),
        "split": split,
        "physics": dict(physics),
        "instances": instance_hashes(suites, split),
        "command": list(sys.argv),
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "rows": None,  # rows this session wrote (None: it did not finish; ``finish`` sets it)
    }


def read(out: Path) -> dict[str, Any] | None:
    """``out/provenance.json`` (None: no such file); another schema is an error, not a guess."""
    path = Path(out) / FILE
    if not path.exists():
        return None
    doc = json.loads(path.read_text())
    if doc.get("schema") != PROVENANCE_SCHEMA:
        raise ValueError(f"{path} has schema {doc.get('schema')!r}, not {PROVENANCE_SCHEMA!r}: use another --out")
    return doc


def write(out: Path, doc: dict[str, Any]) -> Path:
    """``out/provenance.json``, its ``"mixed"`` fields recomputed over the sessions."""
    doc["mixed"] = mixed(doc["runs"])
    path = Path(out) / FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")  # a killed write leaves the old file whole
    tmp.write_text(json.dumps(doc, indent=1, default=str) + "\n")
    tmp.replace(path)
    return path


def _fields(run: dict[str, Any]) -> dict[str, Any]:
    """The compared fields of one session, by the name a message shows."""
    f: dict[str, Any] = {k: run.get("versions", {}).get(k) for k in COMPARED_VERSIONS}
    f |= {f"machine {k}": run.get("machine", {}).get(k) for k in COMPARED_MACHINE}
    f["policy"] = run.get("policy")
    phys = run.get("physics") or {}  # a session from before the option ran exact physics from the start
    f["physics"] = f"{phys.get('physics', 'exact')} from {phys.get('from', 'start')}"
    f |= {f"policy fingerprint on {s}": fp.get("sha") for s, fp in run.get("policies", {}).items()}
    f |= {f"instances {name}": sha for name, sha in run.get("instances", {}).items()}
    return f


def differences(earlier: list[dict[str, Any]], now: dict[str, Any]) -> dict[str, tuple[list, Any]]:
    """Compared fields where ``now`` differs from some earlier session: name -> (earlier values, now).
    A field a session lacks (a suite it did not run) is not compared with it."""
    new = _fields(now)
    out: dict[str, tuple[list, Any]] = {}
    for run in earlier:
        for k, v in _fields(run).items():
            if k in new and v != new[k]:
                have = out.setdefault(k, ([], new[k]))[0]
                if v not in have:
                    have.append(v)
    return out


def mixed(runs: list[dict[str, Any]]) -> list[str]:
    """The compared fields whose value differs between sessions (empty: one provenance)."""
    seen: dict[str, set[str]] = {}
    for run in runs:
        for k, v in _fields(run).items():
            seen.setdefault(k, set()).add(json.dumps(v))
    return sorted(k for k, vs in seen.items() if len(vs) > 1)


def check_resume(
    old: dict[str, Any] | None, new: dict[str, Any], allow_mixed: bool, *, where: str | Path = FILE
) -> dict[str, Any]:
    """The provenance document with session ``new`` added to ``old`` (None: a new directory).

    Refuses (ValueError naming each differing field) when ``new`` differs from an earlier session in the
    physics (MuJoCo, robosuite, LIBERO, NumPy, Torch, the machine's CPU and SIMD), the policy (spec or a
    suite's fingerprint) or an instance file, unless ``allow_mixed``: then the mix is recorded."""
    runs = list((old or {}).get("runs", []))
    diff = differences(runs, new)
    if diff and not allow_mixed:
        said = "; ".join(f"{k}: {', '.join(map(str, was))} there, {now} now" for k, (was, now) in diff.items())
        raise ValueError(
            f"{where} says the rows there were made otherwise ({said}): use another --out, or pass "
            "--allow-mixed to add rows to a mixed board (provenance.json then records every session)"
        )
    doc = {k: v for k, v in (old or {}).items() if k != "runs"}
    return doc | {"schema": PROVENANCE_SCHEMA, "runs": [*runs, new]}


def finish(out: Path, doc: dict[str, Any], *, rows: int, policies: dict[str, dict[str, Any]]) -> Path:
    """Close the last session: the rows it wrote and the policy fingerprints its rows carry. A session
    that wrote no rows is dropped (unless it is the only one: the directory still gets its record)."""
    run = doc["runs"][-1]
    run["rows"] = rows
    run["policies"] = {**policies, **run.get("policies", {})}
    if rows == 0 and len(doc["runs"]) > 1:
        doc["runs"].pop()
    return write(out, doc)
