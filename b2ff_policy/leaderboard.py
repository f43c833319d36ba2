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

Rows are the registered rules (``rules.RULES``) plus the two oracles (``b2ff_policy.board``); columns
per suite All / Grip. / Obj. / Lay. and the average over suites, like the paper's per-suite
selection-rule table. Cells: success with a Wilson 95% interval; each rule is tested against
``no-fix`` with an exact McNemar test on the paired instances (every rule meets the same failure).
With ``--draws K`` every instance also runs K - 1 noise draws (``b2ff_policy.draws``) and the board adds
success over draws, a paired sign-flip test against ``no-fix`` and, with ``--oracle-draws`` (the
candidate oracle in every draw; ``collect-labels`` does it), the learnable ceiling.

Writes into ``--out`` (default ``runs/leaderboard``):

    episodes.jsonl                 one line per (instance, rule, draw): resumable, a killed run loses nothing
    trace.jsonl                    with --trace: one line per decision point of every row (b2ff trace-summary)
    provenance.json                each session that wrote rows: versions, machine, policy, instances, command
    leaderboard.md / .csv / .json  the table (json: also config, timings, shared-prefix savings)
    success_by_type.png            success by failure type per rule, oracle dashed
    oracle_<suite>_<split>.hdf5    the oracle's per-candidate labels + contexts (selector supervision)
    qualitative/                   a few episodes: bank filmstrip (chosen milestone boxed) + MP4s
"""

from __future__ import annotations

import dataclasses
import functools
import json
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import tyro

from b2ff_gym.instances import failure_of, load_instances
from b2ff_gym.jobs import BACKENDS, chunk_jobs, load_done, run_jobs, worker_env
from b2ff_gym.suites import SUITES, get_suite
from b2ff_policy import oracle_data, provenance
from b2ff_policy.board import TYPES, report, shas, write_markdown
from b2ff_policy.draws import SEED_DRAWS, noise_label
from b2ff_policy.harness import EvalConfig, branching_mode, run_instance
from b2ff_policy.online.calibration import SHIPPED, calibration_sha
from b2ff_policy.policies import PolicySpec, fingerprint, make_policy, resolve_factory
from b2ff_policy.protocol import TransportError, capabilities, env_kwargs, is_foresight
from b2ff_policy.qualitative import write_qualitative
from b2ff_policy.recovery import check_actions_only, needs_foresight
from b2ff_policy.reference.policy import CHECKPOINTS
from b2ff_policy.rules import is_deployable
from b2ff_policy.runs import machine, one_torch_thread, row_key
from b2ff_policy.selector.rule import (
    LEARNED,  # the rules that need a selector made for the policy
    find_selector,
    selector_path,
    selector_sha,
)
from b2ff_policy.trace import TRACE_FILE, write_trace
from b2ff_policy.triggers import CONTROLLED, parse_rule_label, rule_label

# where boards and label runs keep their recovery entries by default (b2ff_policy.entry_cache):
# shared between runs, since an entry's key says exactly which prefix it is
ENTRY_CACHE = "runs/entry_cache"


@dataclasses.dataclass(frozen=True)
class LeaderboardConfig:
    """Compare selection rules on held-out failure instances.

    The recovery protocol (paper Sec. 4.1) is set with --recovery.bank.size (M), --recovery.bank.offsets
    (Delta), --recovery.window (W) and --recovery.history (|H_f|).
    """

    # named defaults, which the other flags override: quick (12 test instances over the suites, a video
    # per suite) | full (every test instance, no videos) | regression (6 per suite, no videos). In Python:
    # LEADERBOARD_PRESETS[name]; this field only records which one a run started from
    preset: str = "quick"

    # suites to run: the reference policy on its shipped checkpoints has them all
    suites: Annotated[
        tuple[str, ...], tyro.conf.arg(help_behavior_hint="(default: the shipped suites for reference, else all four)")
    ] = ()
    # policy spec: TARGET[,KEY=VALUE...], TARGET a registered name, an entry point or module:factory;
    # "{suite}" in a value is the suite (b2ff_policy.policies), e.g. reference,checkpoint=runs/policy/{suite}
    policy: str = "reference"
    # instance split (test: held out; train: for choosing things; standard: the 50 standard init states
    # of every task, no failure: the standard-LIBERO column)
    split: str = "test"
    # instances per suite, balanced over failure types; 0: the whole split (150 on test);
    # None: quick, 12 in all split over the suites
    n: int | None = None
    # rules, trigger, seed, M, Delta, W; the recovery-entry cache on by default
    eval: Annotated[EvalConfig, tyro.conf.arg(name="")] = EvalConfig(entry_cache=ENTRY_CACHE)
    workers: int = 2  # processes, one env each
    backend: str = "process"  # process | ray
    qualitative: int = 1  # instances per suite shown as a bank filmstrip + MP4s (0: none)
    # with --draws K: run the candidate oracle in every draw (labels and the learnable ceiling over
    # draws: 5 branches a draw); off: the oracle on draw 0 only
    oracle_draws: bool = False
    # where the rows (episodes.jsonl, resumable), provenance.json, tables, plots and label files go
    out: Path = Path("runs/leaderboard")
    # resume into rows made with other physics (MuJoCo, robosuite, LIBERO, NumPy, Torch, CPU) or another
    # policy; provenance.json records every session and which fields mix
    allow_mixed: bool = False
    # with another --trigger (online, delayed): also run every rule under the controlled trigger, so the
    # board shows both (rows of the other trigger are named rule@trigger)
    controlled_rows: bool = True

    def validate(self) -> None:
        if self.preset not in LEADERBOARD_PRESETS:
            raise ValueError(f"preset {self.preset!r} is not one of {', '.join(LEADERBOARD_PRESETS)}")
        if self.backend not in BACKENDS:
            raise ValueError(f"backend {self.backend!r} is not one of {', '.join(BACKENDS)}")
        if self.n is not None and self.n < 0:
            raise ValueError(f"n must be >= 0, not {self.n}")
        self.eval.validate()
        resolve_factory(PolicySpec.parse(self.policy).target)


# task models a worker's env keeps (B2FFLiberoEnv task_cache): its jobs come in task order, so a job
# that starts on the task the last one ended on builds nothing
TASK_CACHE = 2
QUICK_TOTAL = 12  # the README main job: about 9 min on 2 cores with four suites

# ``b2ff leaderboard --preset NAME`` (other flags override the preset's values)
LEADERBOARD_PRESETS: dict[str, LeaderboardConfig] = {
    "quick": LeaderboardConfig(),  # the README main job: 12 test instances over the suites, 1 video per suite
    "full": LeaderboardConfig(preset="full", n=0, qualitative=0),  # every recoverable test instance (598)
    # the fixed quick board of benchmarks/board_regression.py: 6 instances per suite, no videos
    "regression": LeaderboardConfig(preset="regression", n=6, qualitative=0),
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
        by_type[failure_of(i)[0]].append(i)
    queues = [list(by_type[t]) for t in sorted(by_type)]
    out: list[dict[str, Any]] = []
    while len(out) < n:
        for q in queues:
            if q and len(out) < n:
                out.append(q.pop(0))
    return out


# ---------------------------------------------------------------------- workers
@dataclasses.dataclass(frozen=True)
class _Job:
    suite: str
    policy: str  # the spec
    items: list[
        tuple[dict, tuple[str, ...], tuple[int, ...]]
    ]  # (instance, rules, draws): run these rules in these draws
    config: EvalConfig
    want_context: bool


def _worker(job: _Job) -> list[dict]:
    """One policy per job; the env is the worker's, kept across its jobs with its last task models
    (``jobs.worker_env``, ``TASK_CACHE``); instances of one task in a row."""
    from b2ff_gym.env import B2FFLiberoEnv

    one_torch_thread()
    where = machine()
    spec = PolicySpec.parse(job.policy)
    label = spec.label(job.suite)
    policy = make_policy(spec, job.suite)
    fp = fingerprint(policy)
    caps = capabilities(policy)
    noise = noise_label(job.config.draw_sigma, job.config.draw_from) if caps.deterministic else SEED_DRAWS
    kw = {"inject": True, "physics": job.config.env_physics(), "task_cache": TASK_CACHE, **env_kwargs(policy)}
    env = worker_env(("leaderboard", job.suite, tuple(sorted(kw.items()))), lambda: B2FFLiberoEnv(job.suite, **kw))
    _, how = branching_mode(policy, env, job.config.branching)
    rows: list[dict] = []
    for inst, labels, draws in job.items:
        got = []
        for trig, rules in _by_trigger(labels).items():  # one shared prefix per trigger
            cfg = dataclasses.replace(job.config, rules=rules, trigger=trig)
            try:
                part = run_instance(
                    env, policy, inst, cfg, want_context=job.want_context and trig == CONTROLLED, draws=draws
                )
            except TransportError as err:  # not a result: marked, left out of the board, rerun on resume
                part = transport_rows(inst, rules, draws, cfg.seed, str(err))
            got += [r | {"rule": rule_label(r["rule"], trig)} for r in part]
        for r in got:
            extra = {"draw_noise": noise} if r["draw"] > 0 else {}  # draw 0 has none
            if job.config.physics_from != "start":
                extra["physics_from"] = job.config.physics_from
            rows.append(
                {"policy": label, **r, "policy_sha": fp["sha"], "policy_fingerprint": fp, "branching": how}
                | extra
                | {"machine": where}
            )
    return rows


def _by_trigger(labels: tuple[str, ...]) -> dict[str, tuple[str, ...]]:
    """Rule labels (``b2ff``, ``b2ff@online``) grouped as {trigger: plain rule names}."""
    out: dict[str, list[str]] = {}
    for label in labels:
        rule, trig = parse_rule_label(label)
        out.setdefault(trig, []).append(rule)
    return {t: tuple(r) for t, r in out.items()}


def transport_rows(
    inst: dict[str, Any], rules: tuple[str, ...], draws: tuple[int, ...], seed: int, why: str
) -> list[dict[str, Any]]:
    """The rows of an instance whose remote policy could not be reached or timed out: marked with
    ``transport_error`` (the reason), so the board leaves them out and a resume reruns them."""
    ftype, fbin = failure_of(inst)
    base = {k: inst[k] for k in ("suite", "task_id")} | {"type": ftype, "bin": fbin}
    return [
        {"instance": inst["id"], **base, "rule": r, "seed": seed, "draw": j, "success": False, "error": why}
        | {"transport_error": why}
        for j in draws
        for r in rules
    ]


def finished(done: dict[tuple, dict]) -> dict[tuple, dict]:
    """The rows that are results: a row that met a transport failure (``transport_error``) is not one."""
    return {k: r for k, r in done.items() if not r.get("transport_error")}


def _oracle_path(cfg: LeaderboardConfig, suite: str) -> Path:
    return cfg.out / f"oracle_{suite}_{cfg.split}.hdf5"


# ---------------------------------------------------------------------- main
def run_leaderboard(cfg: LeaderboardConfig) -> dict[str, Any]:
    """Run (resumably) and write the report; returns the JSON summary."""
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
    if cfg.eval.trigger != CONTROLLED:  # every rule under that trigger, by default beside the controlled rows
        other = tuple(rule_label(r, cfg.eval.trigger) for r in rules)
        rules = (*rules, *other) if cfg.controlled_rows else other
        offline = offline if cfg.controlled_rows else []
    cfg.out.mkdir(parents=True, exist_ok=True)
    path = cfg.out / "episodes.jsonl"
    done = finished(load_done(path, row_key))
    # rows are keyed by the policy's label; the fingerprint in them says which version ran them
    for s in suites:
        _check_fingerprint(done, policy_of, s, labels[s], {i["id"] for i in insts[s]}, path)
    _check_draw_noise(done, noise_label(cfg.eval.draw_sigma, cfg.eval.draw_from), path)
    _check_physics(done, cfg.eval, path)
    _check_selectors(done, rules, policy_of, cfg, suites)
    _check_trigger(done, cfg)
    draws = range(cfg.eval.draws)
    per_draw_contexts = cfg.eval.draw_from == "start"  # each draw moved the failure context: its own sample
    oracle_draws = draws if cfg.oracle_draws else range(1)

    def draws_of(label: str) -> range:
        return draws if is_deployable(parse_rule_label(label)[0]) else oracle_draws

    jobs = []
    for s in suites:
        items = []
        for inst in sorted(insts[s], key=lambda i: (i["task_id"], i["id"])):
            todo = {(r, j) for r in rules for j in draws_of(r) if (labels[s], inst["id"], r, seed, j) not in done}
            for r in offline:  # a dataset sample missing or lacking draws: rerun one draw (it gives the context)
                have = [j for j in draws_of(r) if (done.get((labels[s], inst["id"], r, seed, j)) or {}).get("labels")]
                need = [
                    j
                    for j in (have if per_draw_contexts else have[:1])
                    if not oracle_data.has_sample(
                        _oracle_path(cfg, s),
                        inst["id"],
                        seed,
                        draw=j if per_draw_contexts else None,
                        draws=1 if per_draw_contexts else len(oracle_draws),
                    )
                ]
                if need and (per_draw_contexts or not any(x == r for x, _ in todo)):
                    todo.update((r, j) for j in need)
            if todo:  # (rules, draws) groups: the draws that need the same rules run in one call
                by_draw = {j: tuple(r for r in rules if (r, j) in todo) for j in sorted({j for _, j in todo})}
                groups = dict.fromkeys(by_draw.values())
                items.append([(inst, g, tuple(j for j, h in by_draw.items() if h == g)) for g in groups])
        jobs += [
            _Job(s, cfg.policy, [x for inst in part for x in inst], ecfg, bool(offline))
            for part in chunk_jobs(items, cfg.workers, 6)
        ]
    total = len({(j.suite, inst["id"]) for j in jobs for inst, _, _ in j.items})
    prov = _open_provenance(cfg, suites, rules, policy_of, done, will_write=bool(jobs))
    if prov["mixed"]:
        notes = [*notes, f"rows from sessions that differ in {', '.join(prov['mixed'])} (provenance.json)"]
    meta_by_id = {i["id"]: i for s in suites for i in insts[s]}

    def store(rows: list[dict]) -> list[dict]:
        if cfg.eval.trace:
            write_trace(cfg.out / TRACE_FILE, rows)
        new = {row_key(x): x for x in rows}
        written: set[tuple] = set()
        for r in rows:
            ctx = r.pop("_context", None)
            if ctx is None:
                continue
            inst = meta_by_id[r["instance"]]
            # every draw of a context shares o_f, H_f, C_f (noise from the trigger): one sample holds all
            own = (r["draw"],) if per_draw_contexts else tuple(oracle_draws)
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
                "physics": r.get("physics", "exact"),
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
    before = len(done)
    try:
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
    finally:  # a killed run still says how many rows this session wrote
        if prov["opened"]:
            provenance.finish(
                cfg.out, prov["doc"], rows=len(done) - before, policies=_row_fingerprints(done, labels, insts)
            )
    wall = time.perf_counter() - t0
    lost = sorted({r["instance"] for r in done.values() if r.get("transport_error")})
    if lost:
        why = next(r["transport_error"] for r in done.values() if r.get("transport_error"))
        notes = [
            *notes,
            f"{len(lost)} instance(s) met a transport failure and are left out of this board (not counted as "
            f"failures): {', '.join(lost[:5])}{' ...' if len(lost) > 5 else ''} ({why}); rerun the same command "
            "to finish them",
        ]
        print(f"warning: {notes[-1]}")
    done = finished(done)
    summary = report(cfg, suites, labels, insts, rules, done, wall_seconds=wall, ran_instances=total, notes=notes)
    if cfg.qualitative > 0:
        shown = tuple(r for r in rules if parse_rule_label(r)[1] == CONTROLLED)  # filmstrips: controlled rows
        summary["qualitative"] = write_qualitative(cfg, suites, labels, insts, shown, done, summary)
        (cfg.out / "leaderboard.json").write_text(json.dumps(summary, indent=1, default=str) + "\n")
        write_markdown(cfg.out, summary)
    print((cfg.out / "leaderboard.md").read_text())
    return summary


def _selector_of(cfg: LeaderboardConfig, policy: Any, suite: str, rule: str) -> Path:
    """The selector dir that learned ``rule`` uses on ``suite`` (``--selector``, else the defaults)."""
    label = PolicySpec.parse(cfg.policy).label(suite)
    return find_selector(policy, suite, selector_path(cfg.eval.selector, rule), rule, label)


def _with_selector(
    cfg: LeaderboardConfig, policy_of: Callable[[str], Any], suites: list[str], rules: tuple[str, ...]
) -> tuple[tuple[str, ...], list[str]]:
    """The ``b2ff`` rules need a selector trained for this policy on every suite: checked here, before any
    episode. Asked for by name, a missing one is an error; in the default rule set it is left out with a
    note (a third-party policy still gets its board)."""
    notes: list[str] = []
    if not is_foresight(policy_of(suites[0])):  # actions-only: no bank, so no-fix (and what needs no foresight)
        if cfg.eval.rules:
            check_actions_only(policy_of(suites[0]), list(rules))
        keep = tuple(r for r in rules if not needs_foresight(r))
        note = f"{cfg.policy} is an actions-only policy (no bank): it runs {', '.join(keep)} only"
        print(note)
        return keep, [note]
    for rule in LEARNED:
        if rule not in rules:
            continue
        why = []
        for s in suites:
            try:
                _selector_of(cfg, policy_of(s), s, rule)
            except ValueError as err:
                why.append(str(err))
        if not why:
            continue
        if cfg.eval.rules:
            raise ValueError("; ".join(why))
        note = f"rule {rule!r} left out: {why[0]}" + (f" (and {len(why) - 1} more suites)" if len(why) > 1 else "")
        print(note)
        notes.append(note)
        rules = tuple(r for r in rules if r != rule)
    return rules, notes


def default_suites(spec: PolicySpec) -> list[str]:
    """The reference policy on its shipped checkpoints: the suites that have one; any other policy: all."""
    if spec.target == "reference" and "checkpoint" not in dict(spec.kwargs):
        return [s for s in SUITES if (CHECKPOINTS / s / "config.json").exists()]
    return list(SUITES)


def _open_provenance(
    cfg: LeaderboardConfig,
    suites: list[str],
    rules: tuple[str, ...],
    policy_of: Callable[[str], Any],
    done: dict,
    *,
    will_write: bool,
) -> dict[str, Any]:
    """Check this session against ``provenance.json`` and add it there, before any row is written.

    A session that writes no rows (a finished board reported again) is neither checked nor recorded,
    except that a directory without the file gets one. A suite's policy is made here (to fingerprint it)
    only where an earlier session of the same spec recorded one; the rest come from the rows."""
    old = provenance.read(cfg.out)
    if old is not None and not will_write:
        return {"doc": old, "mixed": old.get("mixed", []), "opened": False}
    runs = (old or {}).get("runs", [])
    known = {s for r in runs if r.get("policy") == cfg.policy for s in r.get("policies", {})}
    # a learned rule's policy was made by _with_selector already: its selector costs a hash
    selectors = {
        rule: {s: selector_sha(_selector_of(cfg, policy_of(s), s, rule)) for s in suites}
        for rule in LEARNED
        if rule in rules
    }
    now = provenance.provenance(
        cfg, suites, policies={s: fingerprint(policy_of(s)) for s in suites if s in known}, selectors=selectors
    )
    doc = provenance.check_resume(old, now, cfg.allow_mixed, where=cfg.out / provenance.FILE)
    if old is None and done:
        doc["untracked_rows"] = len(done)  # rows written before this directory had a provenance.json
    provenance.write(cfg.out, doc)
    return {"doc": doc, "mixed": doc["mixed"], "opened": True}


def _row_fingerprints(done: dict, labels: dict[str, str], insts: dict[str, list[dict]]) -> dict[str, dict]:
    """Per suite, the policy fingerprint its rows carry (the workers made the policy; one version per
    suite, as ``_check_fingerprint`` holds)."""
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


def _check_fingerprint(
    done: dict, policy_of: Callable[[str], Any], suite: str, label: str, ids: set[str], path: Path
) -> None:
    """Refuse to resume into rows of another version of the policy (its code or weights changed since),
    or rows without a fingerprint. Only when rows exist is the policy made here, to fingerprint it."""
    rows = [r for k, r in done.items() if k[0] == label and k[1] in ids]
    if not rows:
        return
    if any(not r.get("policy_sha") for r in rows):
        raise ValueError(f"{path} holds rows of policy {label!r} on {suite} without a fingerprint: use another --out")
    have = shas(done, label, ids)
    now = fingerprint(policy_of(suite))["sha"]
    if have != {now}:
        raise ValueError(
            f"{path} holds rows of another version of policy {label!r} on {suite} (fingerprint "
            f"{', '.join(sorted(have - {now}))}; now {now}: its code or weights changed): use another --out, "
            "or delete those rows to rerun them"
        )


def _check_selectors(
    done: dict, rules: tuple[str, ...], policy_of: Callable[[str], Any], cfg: LeaderboardConfig, suites: list[str]
) -> None:
    """Refuse to resume into rows of a learned rule that another selector chose (its ``selector_sha``)."""
    plain = {parse_rule_label(r)[0] for r in rules}
    for rule in LEARNED:
        for s in suites if rule in plain else ():
            have = {
                r.get("selector_sha") for k, r in done.items() if parse_rule_label(k[2])[0] == rule and r["suite"] == s
            } - {None}
            now = selector_sha(_selector_of(cfg, policy_of(s), s, rule)) if have else None
            if have - {now}:
                raise ValueError(
                    f"{cfg.out / 'episodes.jsonl'} holds {rule!r} rows on {s} of another selector "
                    f"({', '.join(sorted(have - {now}))}; now {now}): use another --out, or delete those rows"
                )


def _check_trigger(done: dict, cfg: LeaderboardConfig) -> None:
    """Refuse to resume into rows of a calibrated trigger made with another calibration (``trigger_sha``)."""
    trig = cfg.eval.trigger
    have = {r.get("trigger_sha") for k, r in done.items() if parse_rule_label(k[2])[1] == trig} - {None}
    if not have:
        return

    now = calibration_sha(cfg.eval.trigger_calibration or SHIPPED)
    if have - {now}:
        raise ValueError(
            f"{cfg.out / 'episodes.jsonl'} holds {trig!r} rows of another trigger calibration "
            f"({', '.join(sorted(have - {now}))}; now {now}): use another --out, or delete those rows"
        )


def _check_physics(done: dict, ecfg: EvalConfig, path: Path) -> None:
    """Refuse to resume into rows made under another physics mode (rows without the field are exact's),
    or with it switched at another point (``physics_from``); no ``--allow-mixed`` for this."""
    now = (ecfg.physics, ecfg.physics_from)
    other = {(r.get("physics", "exact"), r.get("physics_from", "start")) for r in done.values()} - {now}
    if ecfg.physics_from == "trigger":  # rows whose episode ended before the trigger never switched
        other -= {("exact", "trigger")}
    if other:
        said = ", ".join(f"physics={p} from {f}" for p, f in sorted(other))
        raise ValueError(
            f"{path} holds rows made with {said}; now physics={now[0]} from {now[1]}: use another --out "
            "(boards of different physics are compared over draws, never mixed)"
        )


def _check_draw_noise(done: dict, now: str, path: Path) -> None:
    """Refuse to resume into draws j > 0 made with other noise (another sigma or start)."""
    other = {r.get("draw_noise") for r in done.values() if int(r.get("draw", 0)) > 0} - {now, SEED_DRAWS}
    if other:
        raise ValueError(
            f"{path} holds draws made with other action noise ({', '.join(sorted(map(str, other)))}; now {now}): "
            "use another --out, or the same --draw-sigma / --draw-from"
        )
