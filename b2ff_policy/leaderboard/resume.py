"""Resuming a board: which rows are results, and the refusals that keep one ``--out`` to one experiment.

A resumed run adds rows to ``episodes.jsonl`` only if they are rows of the same experiment: the same policy
version (fingerprint), selectors (their sha), trigger calibration, physics and draw noise. Each check takes
the rows and the value it compares against; ``check_resume`` runs them all for a ``RunContext``."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from b2ff_policy import provenance
from b2ff_policy.board import shas
from b2ff_policy.draws import SEED_DRAWS, noise_label
from b2ff_policy.online.calibration import SHIPPED, calibration_sha
from b2ff_policy.triggers import parse_rule_label

if TYPE_CHECKING:
    from b2ff_policy.leaderboard.context import RunContext


def finished(done: dict[tuple, dict]) -> dict[tuple, dict]:
    """The rows that are results: a row that met a transport failure (``transport_error``) is not one."""
    return {k: r for k, r in done.items() if not r.get("transport_error")}


def check_resume(ctx: RunContext) -> None:
    """Every refusal below, for the run's finished rows."""
    e, path = ctx.cfg.eval, ctx.rows_path
    for s in ctx.suites:
        ids = {i["id"] for i in ctx.insts[s]}
        check_fingerprint(ctx.done, s, ctx.labels[s], ids, path, lambda s=s: ctx.fingerprint(s)["sha"])
    check_draw_noise(ctx.done, noise_label(e.draw_sigma, e.draw_from), path)
    check_physics(ctx.done, e.physics, e.physics_from, path)
    check_selectors(ctx.done, ctx.selector_shas, path)
    check_trigger(ctx.done, e.trigger, e.trigger_calibration, path)


def check_fingerprint(done: dict, suite: str, label: str, ids: set[str], path: Path, now: Callable[[], str]) -> None:
    """Refuse to resume into rows of another version of the policy (its code or weights changed since),
    or rows without a fingerprint. ``now()`` (the policy's sha) is only asked for when rows exist."""
    rows = [r for k, r in done.items() if k[0] == label and k[1] in ids]
    if not rows:
        return
    if any(not r.get("policy_sha") for r in rows):
        raise ValueError(f"{path} holds rows of policy {label!r} on {suite} without a fingerprint: use another --out")
    have, sha = shas(done, label, ids), now()
    if have != {sha}:
        raise ValueError(
            f"{path} holds rows of another version of policy {label!r} on {suite} (fingerprint "
            f"{', '.join(sorted(have - {sha}))}; now {sha}: its code or weights changed): use another --out, "
            "or delete those rows to rerun them"
        )


def check_selectors(done: dict, selector_shas: dict[str, dict[str, str]], path: Path) -> None:
    """Refuse to resume into rows of a learned rule that another selector chose (``selector_sha``);
    ``selector_shas``: rule -> suite -> the sha of the selector this run uses."""
    for rule, by_suite in selector_shas.items():
        for s, now in by_suite.items():
            have = {
                r.get("selector_sha") for k, r in done.items() if parse_rule_label(k[2])[0] == rule and r["suite"] == s
            } - {None}
            if have - {now}:
                raise ValueError(
                    f"{path} holds {rule!r} rows on {s} of another selector "
                    f"({', '.join(sorted(have - {now}))}; now {now}): use another --out, or delete those rows"
                )


def check_trigger(done: dict, trigger: str, calibration: str | None, path: Path) -> None:
    """Refuse to resume into rows of a calibrated trigger made with another calibration (``trigger_sha``)."""
    have = {r.get("trigger_sha") for k, r in done.items() if parse_rule_label(k[2])[1] == trigger} - {None}
    if not have:
        return
    now = calibration_sha(calibration or SHIPPED)
    if have - {now}:
        raise ValueError(
            f"{path} holds {trigger!r} rows of another trigger calibration "
            f"({', '.join(sorted(have - {now}))}; now {now}): use another --out, or delete those rows"
        )


def check_physics(done: dict, physics: str, physics_from: str, path: Path) -> None:
    """Refuse to resume into rows made under another physics mode (rows without the field are exact's),
    or with it switched at another point (``physics_from``); no ``--allow-mixed`` for this."""
    now = (physics, physics_from)
    other = {(r.get("physics", "exact"), r.get("physics_from", "start")) for r in done.values()} - {now}
    if physics_from == "trigger":  # rows whose episode ended before the trigger never switched
        other -= {("exact", "trigger")}
    if other:
        said = ", ".join(f"physics={p} from {f}" for p, f in sorted(other))
        raise ValueError(
            f"{path} holds rows made with {said}; now physics={now[0]} from {now[1]}: use another --out "
            "(boards of different physics are compared over draws, never mixed)"
        )


def check_draw_noise(done: dict, now: str, path: Path) -> None:
    """Refuse to resume into draws j > 0 made with other noise (another sigma or start)."""
    other = {r.get("draw_noise") for r in done.values() if int(r.get("draw", 0)) > 0} - {now, SEED_DRAWS}
    if other:
        raise ValueError(
            f"{path} holds draws made with other action noise ({', '.join(sorted(map(str, other)))}; now {now}): "
            "use another --out, or the same --draw-sigma / --draw-from"
        )


def open_provenance(ctx: RunContext, *, will_write: bool) -> dict[str, Any]:
    """Check this session against ``provenance.json`` and add it there, before any row is written.

    A session that writes no rows (a finished board reported again) is neither checked nor recorded,
    except that a directory without the file gets one. A suite's policy is fingerprinted here only where an
    earlier session of the same spec recorded one; the rest come from the rows."""
    cfg = ctx.cfg
    old = provenance.read(cfg.out)
    if old is not None and not will_write:
        return {"doc": old, "mixed": old.get("mixed", []), "opened": False}
    runs = (old or {}).get("runs", [])
    known = {s for r in runs if r.get("policy") == cfg.policy for s in r.get("policies", {})}
    now = provenance.provenance(
        cfg.policy,
        cfg.split,
        {"physics": cfg.eval.physics, "from": cfg.eval.physics_from},
        ctx.suites,
        policies={s: ctx.fingerprint(s) for s in ctx.suites if s in known},
        selectors=ctx.selector_shas,
    )
    doc = provenance.check_resume(old, now, cfg.allow_mixed, where=cfg.out / provenance.FILE)
    if old is None and ctx.done:
        doc["untracked_rows"] = len(ctx.done)  # rows written before this directory had a provenance.json
    provenance.write(cfg.out, doc)
    return {"doc": doc, "mixed": doc["mixed"], "opened": True}


def row_fingerprints(done: dict, labels: dict[str, str], insts: dict[str, list[dict]]) -> dict[str, dict]:
    """Per suite, the policy fingerprint its rows carry (the workers made the policy; one version per
    suite, as ``check_fingerprint`` holds)."""
    out = {}
    for s, lab in labels.items():
        ids = {i["id"] for i in insts[s]}
        fp = next(
            (
                r["policy_fingerprint"]
                for k, r in done.items()
                if k[0] == lab and k[1] in ids and "policy_fingerprint" in r
            ),
            None,
        )
        if fp is not None:
            out[s] = fp
    return out
