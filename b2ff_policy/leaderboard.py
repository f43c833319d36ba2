"""``b2ff leaderboard``: every selection rule on the same held-out failure instances (paper Sec. 4.2, App. E-F).

    b2ff leaderboard                                 # quick: 12 test instances over the shipped suites
    b2ff leaderboard --n 0 --suites Object Spatial   # whole test splits (150 instances per suite)
    b2ff leaderboard --rules no-fix fixed-current oracle --backend ray
    b2ff leaderboard --policy "reference,checkpoint=runs/policy/{suite}" --suites Goal Long
    b2ff leaderboard --policy my_pkg.policies:make_vla --suites Goal      # any foresight policy

``--policy`` takes a policy spec (``b2ff_policy.policies``): one spec, a policy per suite. The env is
made with the policy's ``obs_mode`` and chunk length; a policy not declared ``deterministic`` runs every
rule from reset (unbranched), and the report says so. Instances whose failure was not injected under
the policy (the episode ended first, or no valid perturbation) are listed apart and left out of the
rates and the McNemar pairs.

Rows are the registered rules (``rules.RULES``) plus the candidate oracle as an upper bound; columns
per suite All / Grip. / Obj. / Lay. and the average over suites, like the paper's per-suite
selection-rule table. Cells: success with a Wilson 95% interval; each rule is tested against
``no-fix`` with an exact McNemar test on the paired instances (every rule meets the same failure).

Writes into ``--out`` (default ``runs/leaderboard``):

    episodes.jsonl                 one line per (instance, rule): resumable, a killed run loses nothing
    leaderboard.md / .csv / .json  the table (json: also config, timings, shared-prefix savings)
    success_by_type.png            success by failure type per rule, oracle dashed
    oracle_<suite>_<split>.hdf5    the oracle's per-candidate labels + contexts (selector supervision)
    qualitative/                   a few episodes: bank filmstrip (chosen milestone boxed) + MP4s
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import tyro

from b2ff_gym.jobs import BACKENDS, load_done, run_jobs
from b2ff_policy.draws import noise_label
from b2ff_policy.harness import EvalConfig
from b2ff_policy.policies import PolicySpec, make_policy, resolve_factory
from b2ff_policy.rules import is_deployable
from b2ff_policy.runs import machine, one_torch_thread, row_key

TYPES = ("gripper_xy", "object_xy", "object_laydown")
TYPE_SHORT = {"gripper_xy": "Grip.", "object_xy": "Obj.", "object_laydown": "Lay."}


@dataclasses.dataclass(frozen=True)
class LeaderboardConfig:
    """Compare selection rules on held-out failure instances.

    Presets: --preset quick (the default), full (every test instance, no videos), regression (6 per
    suite, no videos). The recovery protocol (paper Sec. 4.1) is set with --recovery.bank.size (M),
    --recovery.bank.offsets (Delta), --recovery.window (W) and --recovery.history (|H_f|).
    """

    # default: every suite with a shipped checkpoint for the reference policy, else all four
    suites: tuple[str, ...] = ()
    # policy spec: TARGET[,KEY=VALUE...], TARGET a registered name, an entry point or module:factory;
    # "{suite}" in a value is the suite (b2ff_policy.policies), e.g. reference,checkpoint=runs/policy/{suite}
    policy: str = "reference"
    split: str = "test"  # instance split (test: held out; train: for choosing things)
    # instances per suite, balanced over failure types; 0: the whole split (150 on test);
    # None: quick, 12 in all split over the suites
    n: int | None = None
    eval: Annotated[EvalConfig, tyro.conf.arg(name="")] = EvalConfig()  # rules, trigger, seed, M, Delta, W
    workers: int = 2  # processes, one env each
    backend: str = "process"  # process | ray
    qualitative: int = 1  # instances per suite shown as a bank filmstrip + MP4s (0: none)
    out: Path = Path("runs/leaderboard")

    def validate(self) -> None:
        if self.backend not in BACKENDS:
            raise ValueError(f"backend {self.backend!r} is not one of {', '.join(BACKENDS)}")
        if self.n is not None and self.n < 0:
            raise ValueError(f"n must be >= 0, not {self.n}")
        self.eval.validate()
        resolve_factory(PolicySpec.parse(self.policy).target)


QUICK_TOTAL = 12  # the README main job: about 9 min on 2 cores with four suites

# ``b2ff leaderboard --preset NAME`` (other flags override the preset's values)
LEADERBOARD_PRESETS: dict[str, LeaderboardConfig] = {
    "quick": LeaderboardConfig(),  # the README main job: 12 test instances over the suites, 1 video per suite
    "full": LeaderboardConfig(n=0, qualitative=0),  # every recoverable test instance (598 over four suites)
    # the fixed quick board of benchmarks/board_regression.py: 6 instances per suite, no videos
    "regression": LeaderboardConfig(n=6, qualitative=0),
}


def per_suite_n(n: int | None, n_suites: int) -> int:
    """Instances per suite: ``n`` as given, or the quick default (QUICK_TOTAL split over the suites,
    rounded down to whole failure-type rounds, at least one round)."""
    if n is not None:
        return n
    rounds = max(1, QUICK_TOTAL // (len(TYPES) * max(1, n_suites)))
    return rounds * len(TYPES)


def balanced(insts: list[dict[str, Any]], n: int) -> list[dict[str, Any]]:
    """The first ``n`` recoverable instances round-robin over failure types (0: all of them). Split files
    are ordered by type, so a plain prefix would hold one type only."""
    usable = [i for i in insts if i.get("recoverable", True)]
    if n == 0 or n >= len(usable):
        return usable
    by_type: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for i in usable:
        by_type[i["failure"]["type"]].append(i)
    queues = [list(by_type[t]) for t in sorted(by_type)]
    out: list[dict[str, Any]] = []
    while len(out) < n:
        for q in queues:
            if q and len(out) < n:
                out.append(q.pop(0))
    return out


# ---------------------------------------------------------------------- statistics
def wilson(k: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score 95% interval of k successes in n trials."""
    if n == 0:
        return (math.nan, math.nan)
    p = k / n
    den = 1 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, mid - half), min(1.0, mid + half))


def mcnemar_exact(b: int, c: int) -> float:
    """Two-sided exact McNemar p-value: b, c = discordant pairs (rule only / baseline only succeeded)."""
    m = b + c
    if m == 0:
        return 1.0
    tail = sum(math.comb(m, i) for i in range(min(b, c) + 1)) / 2**m
    return min(1.0, 2 * tail)


# ---------------------------------------------------------------------- workers
@dataclasses.dataclass(frozen=True)
class _Job:
    suite: str
    policy: str  # the spec
    items: list[tuple[dict, tuple[str, ...], tuple[int, ...]]]  # (instance, rules, draws) to run
    config: EvalConfig
    want_context: bool


def _worker(job: _Job) -> list[dict]:
    """One env and one policy per job; instances of one task in a row (a task switch rebuilds the model)."""
    from b2ff_gym.env import B2FFLiberoEnv
    from b2ff_policy.harness import branching_mode, run_instance
    from b2ff_policy.policies import fingerprint
    from b2ff_policy.protocol import capabilities

    one_torch_thread()
    where = machine()
    noise = noise_label(job.config.draw_sigma, job.config.draw_from)
    spec = PolicySpec.parse(job.policy)
    label = spec.label(job.suite)
    policy = make_policy(spec, job.suite)
    fp = fingerprint(policy)
    caps = capabilities(policy)
    env = B2FFLiberoEnv(job.suite, inject=True, obs_mode=caps.obs_mode, action_chunk=policy.chunk_length)
    _, how = branching_mode(policy, env, job.config.branching)
    rows: list[dict] = []
    try:
        for inst, rules, draws in job.items:
            cfg = dataclasses.replace(job.config, rules=rules)
            for r in run_instance(env, policy, inst, cfg, want_context=job.want_context, draws=draws):
                extra = {"draw_noise": noise} if r["draw"] > 0 else {}  # draw 0 has none
                rows.append(
                    {"policy": label, **r, "policy_sha": fp["sha"], "policy_fingerprint": fp, "branching": how}
                    | extra
                    | {"machine": where}
                )
    finally:
        env.close()
    return rows


def _oracle_path(cfg: LeaderboardConfig, suite: str) -> Path:
    return cfg.out / f"oracle_{suite}_{cfg.split}.hdf5"


# ---------------------------------------------------------------------- main
def run_leaderboard(cfg: LeaderboardConfig) -> dict[str, Any]:
    """Run (resumably) and write the report; returns the JSON summary."""
    from b2ff_gym.instances import load_instances
    from b2ff_gym.suites import get_suite
    from b2ff_policy import oracle_data

    cfg.validate()
    rules = cfg.eval.rule_names()
    seed = cfg.eval.seed
    spec = PolicySpec.parse(cfg.policy)
    suites = [get_suite(s).name for s in cfg.suites] or default_suites(spec)
    if not suites:
        raise FileNotFoundError("no shipped reference checkpoint: pass --suites and --policy")
    labels = {s: spec.label(s) for s in suites}  # the policy's name in the rows
    policy_of = functools.cache(lambda s: make_policy(spec, s))  # made once per suite, for the checks below

    rules, notes = _with_selector(cfg, policy_of, suites, rules)
    n = per_suite_n(cfg.n, len(suites))
    insts = {s: balanced(load_instances(s, cfg.split), n) for s in suites}
    ecfg = dataclasses.replace(cfg.eval, rules=rules)
    offline = [r for r in rules if not is_deployable(r)]  # the oracle: its labels are stored as HDF5
    cfg.out.mkdir(parents=True, exist_ok=True)
    path = cfg.out / "episodes.jsonl"
    done = load_done(path, row_key)
    # rows are keyed by the policy's label; the fingerprint in them says which version ran them
    for s in suites:
        _check_fingerprint(done, policy_of, s, labels[s], {i["id"] for i in insts[s]}, path)
    _check_draw_noise(done, noise_label(cfg.eval.draw_sigma, cfg.eval.draw_from), path)
    draws = range(cfg.eval.draws)
    per_draw_contexts = cfg.eval.draw_from == "start"  # each draw moved the failure context: its own sample

    jobs = []
    for s in suites:
        items = []
        for inst in sorted(insts[s], key=lambda i: (i["task_id"], i["id"])):
            todo = {(r, j) for j in draws for r in rules if (labels[s], inst["id"], r, seed, j) not in done}
            for r in offline:
                for j in draws:
                    orow = done.get((labels[s], inst["id"], r, seed, j))
                    if (
                        orow is not None
                        and orow.get("labels")  # no labels: the episode ended before the trigger, no sample
                        and not oracle_data.has_sample(
                            _oracle_path(cfg, s),
                            inst["id"],
                            seed,
                            draw=j if per_draw_contexts else None,
                            draws=1 if per_draw_contexts else cfg.eval.draws,
                        )
                    ):
                        todo.add((r, j))  # its dataset sample is missing or lacks draws: rerun it
            if todo:
                todo_rules = tuple(r for r in rules if any(x == r for x, _ in todo))
                items.append((inst, todo_rules, tuple(sorted({j for _, j in todo}))))
        per_job = max(1, min(6, -(-len(items) // max(1, cfg.workers))))
        jobs += [
            _Job(s, cfg.policy, items[k : k + per_job], ecfg, bool(offline)) for k in range(0, len(items), per_job)
        ]
    total = sum(len(j.items) for j in jobs)
    meta_by_id = {i["id"]: i for s in suites for i in insts[s]}

    def store(rows: list[dict]) -> list[dict]:
        new = {row_key(x): x for x in rows}
        written: set[tuple] = set()
        for r in rows:
            ctx = r.pop("_context", None)
            if ctx is None:
                continue
            inst = meta_by_id[r["instance"]]
            # every draw of a context shares o_f, H_f, C_f (noise from the trigger): one sample holds all
            own = (r["draw"],) if per_draw_contexts else tuple(draws)
            sample = (r["instance"], own[0] if per_draw_contexts else None)
            if sample in written:
                continue
            written.add(sample)

            def got(rule: str, j: int, r: dict = r) -> dict | None:
                k = (r["policy"], r["instance"], rule, r["seed"], j)
                return new.get(k) or done.get(k)

            oracle_rows = [got(r["rule"], j) for j in own]
            nofix_rows = [got("no-fix", j) for j in own]
            if any(x is None or len(x["labels"]) != len(r["labels"]) for x in oracle_rows):
                continue  # a draw is missing (an interrupted run): the next run completes the sample
            ctx = dict(ctx)
            ctx["labels"] = np.asarray(oracle_rows[0]["labels"], bool)  # draw 0's (or this draw's)
            ctx["draw_labels"] = np.asarray([x["labels"] for x in oracle_rows], bool).reshape(len(own), -1)
            ctx["draws"] = np.asarray(own, np.int64)
            if all(x is not None for x in nofix_rows):
                ctx["no_fix_draws"] = np.asarray([x["success"] for x in nofix_rows], bool)
            attrs = {
                "no_fix_success": "" if nofix_rows[0] is None else bool(nofix_rows[0]["success"]),
                "instance": r["instance"] if not per_draw_contexts else oracle_data.context_id(r["instance"], own[0]),
                "source_instance": r["instance"],
                "draw": own[0] if per_draw_contexts else -1,  # -1: the sample holds every draw
                "draw_noise": noise_label(cfg.eval.draw_sigma, cfg.eval.draw_from),
                "suite": r["suite"],
                "task_id": r["task_id"],
                "type": r["type"],
                "bin": r["bin"],
                "seed": r["seed"],
                "policy": r["policy"],
                "policy_sha": r["policy_sha"],
                "init_state_id": inst["init_state_id"],
            }
            oracle_data.write_sample(
                _oracle_path(cfg, r["suite"]),
                r["instance"],
                r["seed"],
                ctx,
                attrs,
                draw=own[0] if per_draw_contexts else None,
            )
        return rows

    t0 = time.perf_counter()
    run_jobs(
        path,
        _worker,
        jobs,
        total,
        workers=cfg.workers,
        desc="leaderboard instances",
        key=row_key,
        done=done,
        backend=cfg.backend,
        on_rows=store,
        progress=lambda rows: len({r["instance"] for r in rows}),
        unit="inst",
    )
    wall = time.perf_counter() - t0
    summary = report(cfg, suites, labels, insts, rules, done, wall_seconds=wall, ran_instances=total, notes=notes)
    if cfg.qualitative > 0:
        from b2ff_policy.qualitative import write_qualitative

        summary["qualitative"] = write_qualitative(cfg, suites, labels, insts, rules, done, summary)
        (cfg.out / "leaderboard.json").write_text(json.dumps(summary, indent=1, default=str) + "\n")
        _write_markdown(cfg, summary)
    print((cfg.out / "leaderboard.md").read_text())
    return summary


def _with_selector(
    cfg: LeaderboardConfig, policy_of: Callable[[str], Any], suites: list[str], rules: tuple[str, ...]
) -> tuple[tuple[str, ...], list[str]]:
    """The ``b2ff`` rule needs a selector trained for this policy on every suite: checked here, before any
    episode. Asked for by name, a missing one is an error; in the default rule set it is left out with a
    note (a third-party policy still gets its board)."""
    from b2ff_policy.selector.rule import find_selector

    if "b2ff" not in rules:
        return rules, []
    why = []
    for s in suites:
        try:
            find_selector(policy_of(s), s, cfg.eval.selector)
        except ValueError as err:
            why.append(str(err))
    if not why:
        return rules, []
    if cfg.eval.rules:
        raise ValueError("; ".join(why))
    note = f"rule 'b2ff' left out: {why[0]}" + (f" (and {len(why) - 1} more suites)" if len(why) > 1 else "")
    print(note)
    return tuple(r for r in rules if r != "b2ff"), [note]


def default_suites(spec: PolicySpec) -> list[str]:
    """The reference policy on its shipped checkpoints: the suites that have one; any other policy: all."""
    from b2ff_gym.suites import SUITES
    from b2ff_policy.reference.policy import CHECKPOINTS

    if spec.target == "reference" and "checkpoint" not in dict(spec.kwargs):
        return [s for s in SUITES if (CHECKPOINTS / s / "config.json").exists()]
    return list(SUITES)


def _check_fingerprint(
    done: dict, policy_of: Callable[[str], Any], suite: str, label: str, ids: set[str], path: Path
) -> None:
    """Refuse to resume into rows of another version of the policy (its code or weights changed since),
    or rows without a fingerprint. Only when rows exist is the policy made here, to fingerprint it."""
    from b2ff_policy.policies import fingerprint

    rows = [r for k, r in done.items() if k[0] == label and k[1] in ids]
    if not rows:
        return
    if any(not r.get("policy_sha") for r in rows):
        raise ValueError(f"{path} holds rows of policy {label!r} on {suite} without a fingerprint: use another --out")
    shas = _shas(done, label, ids)
    now = fingerprint(policy_of(suite))["sha"]
    if shas != {now}:
        raise ValueError(
            f"{path} holds rows of another version of policy {label!r} on {suite} (fingerprint "
            f"{', '.join(sorted(shas - {now}))}; now {now}: its code or weights changed): use another --out, "
            "or delete those rows to rerun them"
        )


def _check_draw_noise(done: dict, now: str, path: Path) -> None:
    """Refuse to resume into draws j > 0 made with other noise (another sigma or start)."""
    other = {r.get("draw_noise") for r in done.values() if int(r.get("draw", 0)) > 0} - {now}
    if other:
        raise ValueError(
            f"{path} holds draws made with other action noise ({', '.join(sorted(map(str, other)))}; now {now}): "
            "use another --out, or the same --draw-sigma / --draw-from"
        )


def _cell(k: int, n: int) -> dict[str, Any]:
    lo, hi = wilson(k, n)
    return {"k": k, "n": n, "rate": k / n if n else math.nan, "lo": lo, "hi": hi}


def report(
    cfg: LeaderboardConfig,
    suites: list[str],
    labels: dict[str, str],
    insts: dict[str, list[dict]],
    rules: tuple[str, ...],
    done: dict,
    *,
    wall_seconds: float = 0.0,
    ran_instances: int = 0,
    notes: list[str] | None = None,
) -> dict[str, Any]:
    """Tables from the finished rows of the selected instances: md, csv, json and the PNG.

    An instance with a row whose failure was not injected (``injected`` false: the episode ended before
    the failure step, or no valid perturbation existed) tests no recovery: it is listed under
    ``uninjected`` and left out of every rate and McNemar pair of its suite."""
    cells: dict[str, dict[str, dict[str, Any]]] = defaultdict(dict)  # rule -> "suite/type" -> cell
    tests: dict[str, dict[str, dict[str, Any]]] = defaultdict(dict)  # rule -> suite -> mcnemar
    missing = 0
    steps = {"executed": 0, "independent": 0}
    uninjected: dict[str, list[str]] = {}
    branching: dict[str, list[str]] = {}
    for s in suites:
        got = {(i["id"], r): done.get((labels[s], i["id"], r, cfg.eval.seed, 0)) for i in insts[s] for r in rules}
        missing += sum(v is None for v in got.values())
        uninjected[s] = [
            i["id"] for i in insts[s] if any(got[(i["id"], r)] and not got[(i["id"], r)]["injected"] for r in rules)
        ]
        branching[s] = sorted({x.get("branching") or "" for x in got.values() if x is not None} - {""})
        for x in got.values():  # the steps a run executed count whether or not the instance is rated
            if x is not None:
                steps["executed"] += int(x.get("new_sim_steps", x["sim_steps"]))
                steps["independent"] += (
                    # a rule run offline (the oracle) ran every candidate
                    sum(x.get("candidate_sim_steps") or []) if not is_deployable(x["rule"]) else int(x["sim_steps"])
                )
        rated = [i for i in insts[s] if i["id"] not in set(uninjected[s])]
        for r in rules:
            rows = [got[(i["id"], r)] for i in rated if got[(i["id"], r)] is not None]
            cells[r][f"{s}/all"] = _cell(sum(x["success"] for x in rows), len(rows))
            for t in TYPES:
                sub = [x for x in rows if x["type"] == t]
                cells[r][f"{s}/{t}"] = _cell(sum(x["success"] for x in sub), len(sub))
            if r != "no-fix" and "no-fix" in rules:
                pairs = [(got[(i["id"], r)], got[(i["id"], "no-fix")]) for i in rated]
                pairs = [(a["success"], b["success"]) for a, b in pairs if a is not None and b is not None]
                b = sum(a and not c for a, c in pairs)
                c = sum(c and not a for a, c in pairs)
                tests[r][s] = {"rule_only": b, "no_fix_only": c, "p": mcnemar_exact(b, c), "pairs": len(pairs)}
    for r in rules:
        rates = [cells[r][f"{s}/all"]["rate"] for s in suites]
        cells[r]["avg"] = {"rate": float(np.mean(rates)) if rates else math.nan}
    saved = 1 - steps["executed"] / steps["independent"] if steps["independent"] else 0.0
    summary = {
        "config": {k: str(v) if isinstance(v, Path) else v for k, v in dataclasses.asdict(cfg).items()},
        "rules": list(rules),
        "suites": suites,
        "policies": labels,
        "policy_fingerprints": _fingerprints(done, labels, insts, suites),
        "instances": {s: len(insts[s]) for s in suites},
        "rated_instances": {s: len(insts[s]) - len(uninjected[s]) for s in suites},
        "uninjected": uninjected,
        "branching": branching,
        "missing_rows": missing,
        "cells": cells,
        "mcnemar_vs_no_fix": tests,
        "sim_steps": {**steps, "saved_fraction": saved},
        "wall_seconds": round(wall_seconds, 1),
        "ran_instances": ran_instances,
        "notes": list(notes or []),
    }
    (cfg.out / "leaderboard.json").write_text(json.dumps(summary, indent=1, default=str) + "\n")
    _write_csv(cfg, summary)
    _write_markdown(cfg, summary)
    _plot(cfg, summary)
    return summary


def _fingerprints(done: dict, labels: dict[str, str], insts: dict[str, list[dict]], suites: list[str]) -> dict:
    """The policy fingerprint sha per suite, as its rows carry it (None: no rows yet)."""
    out: dict[str, str | None] = {}
    for s in suites:
        out[s] = ", ".join(sorted(_shas(done, labels[s], {i["id"] for i in insts[s]}))) or None
    return out


def _shas(done: dict, label: str, ids: set[str]) -> set[str]:
    return {r.get("policy_sha") for k, r in done.items() if k[0] == label and k[1] in ids} - {None}


def _pct(c: dict[str, Any], ci: bool = False) -> str:
    if not c.get("n") and "k" in c:
        return "-"
    s = f"{100 * c['rate']:.1f}"
    return s + (f" [{100 * c['lo']:.0f}–{100 * c['hi']:.0f}]" if ci else "")


def _write_markdown(cfg: LeaderboardConfig, sm: dict[str, Any]) -> None:
    suites, rules, cells = sm["suites"], sm["rules"], sm["cells"]
    lines = [
        f"# B2FF leaderboard — `{cfg.split}` split, seed {cfg.eval.seed}",
        "",
        "Success (%) per suite and failure type (Grip. = gripper XY offset, Obj. = object XY shift, Lay. = object",
        "laydown); *All* with its Wilson 95% interval. *p*: exact McNemar test against `no-fix` on the paired",
        "instances. `oracle` = best candidate in hindsight (upper bound, not deployable).",
        "",
        "Instances: "
        + ", ".join(f"{s} {sm['instances'][s]}" for s in suites)
        + ". Policies: "
        + ", ".join(f"{s} `{sm['policies'][s]}` ({(sm['policy_fingerprints'].get(s) or '?')})" for s in suites)
        + ".",
        "",
    ]
    lines += [f"- {x}" for x in sm.get("notes", [])]
    for s in suites:
        un = sm["uninjected"][s]
        if un:
            lines.append(
                f"- {s}: {len(un)} instance(s) not injected under this policy (the episode ended before the "
                f"failure step, or no valid perturbation), left out of the rates and McNemar pairs "
                f"({sm['rated_instances'][s]} rated): {', '.join(f'`{i}`' for i in un)}"
            )
        if any(b.startswith("unbranched") for b in sm["branching"].get(s, [])):
            lines.append(f"- {s}: {'; '.join(sm['branching'][s])}.")
    if lines[-1] != "":
        lines.append("")
    lines += ["| rule | " + " | ".join(suites) + " | Avg |", "|" + "---|" * (len(suites) + 2)]
    for r in rules:  # the compact table: All with its interval per suite, and the average
        name = r if is_deployable(r) else f"**{r}**"
        cols = [_pct(cells[r][f"{s}/all"], ci=True) for s in suites]
        lines.append(f"| {name} | " + " | ".join(cols) + f" | {100 * cells[r]['avg']['rate']:.1f} |")
    lines += ["", "Per failure type, with McNemar against `no-fix` (+rule only / −no-fix only):", ""]
    head = ["rule"]
    for s in suites:
        head += [f"{s} All", *(f"{s} {TYPE_SHORT[t]}" for t in TYPES), f"{s} p"]
    head.append("Avg")
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rules:
        row = [r if is_deployable(r) else f"**{r}**"]
        for s in suites:
            row.append(_pct(cells[r][f"{s}/all"], ci=True))
            row += [_pct(cells[r][f"{s}/{t}"]) for t in TYPES]
            t = sm["mcnemar_vs_no_fix"].get(r, {}).get(s)
            row.append(f"{t['p']:.3f} (+{t['rule_only']}/−{t['no_fix_only']})" if t else "")
        row.append(f"{100 * cells[r]['avg']['rate']:.1f}")
        lines.append("| " + " | ".join(row) + " |")
    st = sm["sim_steps"]
    lines += [
        "",
        f"Shared-prefix branching: {st['executed']:,} sim steps executed for episodes that would take "
        f"{st['independent']:,} run independently ({100 * st['saved_fraction']:.1f}% saved). "
        f"Wall time of this run: {sm['wall_seconds']} s for {sm['ran_instances']} instances not already done.",
    ]
    if sm["missing_rows"]:
        lines.append(f"\n**{sm['missing_rows']} (instance, rule) results are missing** (a failed or interrupted run).")
    if sm.get("qualitative"):
        lines += ["", "## Qualitative episodes", ""]
        for q in sm["qualitative"]:
            lines.append(f"- `{q['instance']}` ({q['type']}): bank filmstrip [{q['filmstrip']}]({q['filmstrip']})")
            for v in q["videos"]:
                lines.append(
                    f"  - `{v['rule']}`: {'success' if v['success'] else 'failure'} — [{v['mp4']}]({v['mp4']})"
                )
    lines += [
        "",
        "Files: `episodes.jsonl` (per episode), `leaderboard.csv`, `leaderboard.json`, `success_by_type.png`.",
    ]
    (cfg.out / "leaderboard.md").write_text("\n".join(lines) + "\n")


def _write_csv(cfg: LeaderboardConfig, sm: dict[str, Any]) -> None:
    import csv

    with open(cfg.out / "leaderboard.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["suite", "rule", "type", "n", "successes", "rate", "wilson_lo", "wilson_hi", "mcnemar_p_vs_no_fix"])
        for r in sm["rules"]:
            for s in sm["suites"]:
                p = sm["mcnemar_vs_no_fix"].get(r, {}).get(s, {}).get("p", "")
                for t in ("all", *TYPES):
                    c = sm["cells"][r][f"{s}/{t}"]
                    w.writerow([s, r, t, c["n"], c["k"], c["rate"], c["lo"], c["hi"], p if t == "all" else ""])


def _plot(cfg: LeaderboardConfig, sm: dict[str, Any]) -> None:
    """Success by failure type per rule; the oracle as a dashed line per type (paper Fig. 'Failure-
    injected LIBERO analysis' (a))."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    suites, rules = sm["suites"], [r for r in sm["rules"] if is_deployable(r)]
    bounds = [r for r in sm["rules"] if not is_deployable(r)]
    fig, axes = plt.subplots(
        1, len(suites), figsize=(1.2 + 0.55 * len(rules) * len(TYPES) / 2 * len(suites), 3.2), squeeze=False
    )
    width = 0.8 / max(1, len(rules))
    cmap = plt.get_cmap("tab10")
    for ax, s in zip(axes[0], suites, strict=True):
        for j, r in enumerate(rules):
            xs = np.arange(len(TYPES)) + (j - (len(rules) - 1) / 2) * width
            ys = [100 * sm["cells"][r][f"{s}/{t}"]["rate"] for t in TYPES]
            ax.bar(xs, ys, width, label=r, color=cmap(j % 10))
        for b in bounds:
            for i, t in enumerate(TYPES):
                y = 100 * sm["cells"][b][f"{s}/{t}"]["rate"]
                ax.hlines(y, i - 0.45, i + 0.45, colors="k", linestyles="dashed", label=b if i == 0 else None)
        ax.set_xticks(np.arange(len(TYPES)), [TYPE_SHORT[t] for t in TYPES])
        ax.set_ylim(0, 100)
        ax.set_title(f"{s} ({sm['instances'][s]} instances)", fontsize=9)
        ax.set_ylabel("success (%)")
    axes[0][-1].legend(fontsize=6, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    fig.savefig(cfg.out / "success_by_type.png", dpi=150)
    plt.close(fig)
