"""Evaluation harness: (policy, rules) over failure instances, paired and resumable (issue 5, sec. 5).

Per instance, *shared-prefix branching* (the default for a deterministic policy) runs the nominal
prefix once, up to the decision point where the trigger fires, snapshots the env and the wrapper, and
branches every rule from that exact state (a paired design: all rules meet the same failure state).
Rules that hold one candidate of C_f fixed for the window (``holds_selection``) and pick the same
candidate produce the same episode, so each candidate's branch runs once and is shared, also with the
candidate oracle (paper App. F: run every candidate, succeed if any does), whose per-candidate labels
are the counterfactual supervision of the learned selector (``oracle_context``).

Without branching (``branching="off"``, or a policy that is not ``deterministic``) each rule runs its
own episode from reset, exactly like ``run_recovery_episode``.

The rules' rng (``random``, ``jittered-nominal``) is seeded per instance from (run seed, instance id),
the same for every rule of the instance (``rule_seed``). The env may be the one ``gym.make`` returns:
snapshots go to the first ``b2ff_gym.snapshot.Snapshotable`` env under its wrappers.

A policy that returns NaN or a wrong shape fails that episode with the reason recorded; the run goes on.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import time
from typing import Any

import numpy as np

from b2ff_gym.snapshot import find_snapshotable
from b2ff_policy.protocol import ForesightPolicy, Observation, TaskInfo, capabilities, check_observations
from b2ff_policy.recovery import RecoveryConfig, RecoveryWrapper
from b2ff_policy.rollout import bad_chunk, check_chunk_length
from b2ff_policy.rules import ChosenCandidate, NoFix, make_rule
from b2ff_policy.triggers import make_trigger

ORACLE = "oracle"  # the candidate oracle's rule name (offline: it needs the env's snapshot)
BRANCHING = ("auto", "on", "off")


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """What one harness run compares."""

    rules: tuple[str, ...] = ("no-fix", "replan", "fixed-current", "random", "visual-nearest", ORACLE)
    trigger: str = "controlled"  # registered trigger name (triggers.TRIGGERS)
    recovery: RecoveryConfig = RecoveryConfig()  # M, Delta, W, history (paper Sec. 4.1)
    seed: int = 0
    branching: str = "auto"  # auto: on for a deterministic policy | on | off


@dataclasses.dataclass
class _Run:
    """The end of one (branch of an) episode."""

    success: bool
    sim_steps: int
    new_sim_steps: int  # env steps this run executed itself
    info: dict[str, Any]
    wrapper: RecoveryWrapper
    error: str | None
    seconds: float


def _run_to_end(
    env: Any, w: RecoveryWrapper, obs: Observation, info: dict[str, Any], *, stop_at_trigger: bool
) -> tuple:
    """Step ``w`` from (obs, info) until the episode ends (or, with ``stop_at_trigger``, until the
    trigger would fire). Returns (obs, info, ended, success, error, new_steps)."""
    start = int(info.get("episode_sim_steps", 0))
    term = trunc = False
    while not (term or trunc):
        if stop_at_trigger and w.would_trigger(obs, info):
            return obs, info, False, False, None, int(info.get("episode_sim_steps", 0)) - start
        a = w.step(obs, info)
        bad = bad_chunk(a, w.chunk_length)
        if bad:
            return obs, info, True, False, bad, int(info.get("episode_sim_steps", 0)) - start
        obs, _, term, trunc, info = env.step(a)
    return obs, info, True, bool(term), None, int(info.get("episode_sim_steps", 0)) - start


def _row(instance: dict[str, Any], rule: str, seed: int, run: _Run, **extra: Any) -> dict[str, Any]:
    rec = run.wrapper.record
    fail = run.info.get("failure") or {}
    first = rec.recoveries[0] if rec.recoveries else None
    return {
        "instance": instance["id"],
        "suite": instance["suite"],
        "task_id": instance["task_id"],
        "type": instance["failure"]["type"],
        "bin": instance["failure"]["bin"],
        "rule": rule,
        "seed": seed,
        "success": run.success and run.error is None,
        "injected": bool(fail.get("injected")),
        "sim_steps": run.sim_steps,
        "new_sim_steps": run.new_sim_steps,
        "f": rec.f,
        "chosen_offset": rec.chosen_offset,
        "chosen_index": first["candidate_indices"][first["chosen"]] if first and first["chosen"] is not None else None,
        "candidate_indices": first["candidate_indices"] if first else None,
        "scores": first["scores"] if first else None,
        "modes": "".join("j" if m == "joint" else "a" for m in rec.modes),
        "bank_seconds": round(rec.bank_seconds, 4),
        "select_seconds": round(first["select_seconds"], 5) if first else None,
        "seconds": round(run.seconds, 3),
        "error": run.error,
        **extra,
    }


def instance_options(instance: dict[str, Any]) -> dict[str, Any]:
    """``env.reset`` options that replay one committed failure instance."""
    return {"instance": {k: instance[k] for k in ("suite", "task_id", "init_state_id", "failure")}}


def rule_seed(seed: int, instance_id: str) -> int:
    """The rules' rng seed of one instance: from (run seed, instance id), so ``random`` draws anew on
    every instance, the same for every rule of the instance (paired design)."""
    digest = hashlib.sha256(f"{seed}/{instance_id}".encode()).digest()
    return int.from_bytes(digest[:8], "little")


def reset_episode(env: Any, w: RecoveryWrapper, instance: dict[str, Any], seed: int) -> tuple[Observation, dict]:
    """Reset ``env`` to ``instance`` and ``w`` for it (policy seed, task metadata, the rules' rng)."""
    obs, info = env.reset(seed=seed, options=instance_options(instance))
    task = TaskInfo.from_info(info, suite=instance.get("suite"))
    w.reset(info["instruction"], seed=seed, task=task, rule_seed=rule_seed(seed, instance["id"]))
    return obs, info


def branching_mode(policy: ForesightPolicy, env: Any, branching: str) -> tuple[bool, str]:
    """(branched, why): shared-prefix branching for a deterministic policy on a Snapshotable env."""
    if branching not in BRANCHING:
        raise ValueError(f"branching {branching!r} is not one of {', '.join(BRANCHING)}")
    det = capabilities(policy).deterministic
    try:
        find_snapshotable(env)
        snap = True
    except TypeError:
        snap = False
    if branching == "off":
        return False, "unbranched: --branching off"
    if not snap:
        if branching == "on":
            find_snapshotable(env)  # raises, naming what is missing
        return False, "unbranched: the env has no snapshot()/restore()"
    if branching == "on" or det:
        return True, "shared-prefix branching" + ("" if det else " (forced on a policy not declared deterministic)")
    return False, "unbranched: the policy does not declare deterministic = True; every rule ran from reset"


def run_instance(
    env: Any, policy: ForesightPolicy, instance: dict[str, Any], config: EvalConfig, *, want_context: bool = False
) -> list[dict[str, Any]]:
    """One row per rule of ``config.rules`` for one instance (env made with ``inject=True, action_chunk=L``).

    With ``want_context`` the oracle's row carries ``"_context"``: the recovery context and labels as
    arrays (``oracle_context``), for the caller to store; it is not JSON.
    """
    rules = list(config.rules)
    for r in rules:
        if r != ORACLE:
            make_rule(r)  # unknown names fail before any episode runs
    check_chunk_length(env, policy)
    check_observations(policy, env)
    branched, _ = branching_mode(policy, env, config.branching)
    if ORACLE in rules:
        find_snapshotable(env)  # the oracle branches from the failure snapshot: say so before running
    if not branched:
        rows = [_unbranched(env, policy, instance, config, r) for r in rules if r != ORACLE]
        if ORACLE in rules:  # the oracle branches from the failure snapshot in any case
            rows += _branched(env, policy, instance, dataclasses.replace(config, rules=(ORACLE,)), want_context)
        order = {r: i for i, r in enumerate(rules)}
        return sorted(rows, key=lambda row: order[row["rule"]])
    return _branched(env, policy, instance, config, want_context)


def run_recovery_episode(env: Any, wrapper: RecoveryWrapper, instance: dict[str, Any], *, seed: int = 0) -> dict:
    """One instance, start to end, with an already-built wrapper (no branching); one row."""
    t0 = time.perf_counter()
    obs, info = reset_episode(env, wrapper, instance, seed)
    obs, info, _, ok, err, steps = _run_to_end(env, wrapper, obs, info, stop_at_trigger=False)
    run = _Run(ok, int(info.get("episode_sim_steps", 0)), steps, info, wrapper, err, time.perf_counter() - t0)
    return _row(instance, wrapper.rule.name, seed, run, branched=False, prefix_sim_steps=0, reused=False)


def _unbranched(env: Any, policy: ForesightPolicy, instance: dict, config: EvalConfig, rule: str) -> dict:
    bound = {"policy": policy, "suite": instance.get("suite")}
    w = RecoveryWrapper(policy, make_rule(rule, **bound), make_trigger(config.trigger, **bound), config.recovery)
    return {**run_recovery_episode(env, w, instance, seed=config.seed), "rule": rule}


def _branched(env: Any, policy: ForesightPolicy, instance: dict, config: EvalConfig, want_context: bool) -> list[dict]:
    seed = config.seed
    t0 = time.perf_counter()
    bound = {"policy": policy, "suite": instance.get("suite")}
    w0 = RecoveryWrapper(policy, NoFix(), make_trigger(config.trigger, **bound), config.recovery)
    obs, info = reset_episode(env, w0, instance, seed)
    obs, info, ended, ok, err, prefix = _run_to_end(env, w0, obs, info, stop_at_trigger=True)
    prefix_seconds = time.perf_counter() - t0
    common = {"branched": True, "prefix_sim_steps": prefix}
    if ended:  # the episode ended before the trigger fired: every rule's episode is this one
        run = _Run(ok, int(info.get("episode_sim_steps", 0)), prefix, info, w0, err, prefix_seconds)
        rows = []
        for i, r in enumerate(config.rules):
            row = _row(instance, r, seed, dataclasses.replace(run, new_sim_steps=prefix if i == 0 else 0), **common)
            rows.append({**row, "reused": i > 0, "labels": [] if r == ORACLE else None})
        return rows
    senv = find_snapshotable(env)
    snap = senv.snapshot()
    obs_f, info_f = copy.deepcopy(obs), copy.deepcopy(info)
    cache: dict[int, _Run] = {}  # candidate position in C_f -> its branch

    def branch(rule: Any) -> tuple[_Run, bool]:
        t1 = time.perf_counter()
        senv.restore(snap)
        w = w0.fork(rule)
        a = w.step(copy.deepcopy(obs_f), copy.deepcopy(info_f))  # enters recovery: the rule selects
        sel = w.selection
        key = sel.candidate if (sel is not None and w.rule.holds_selection) else None
        if key is not None and key in cache:
            hit = cache[key]
            w.record.modes = list(hit.wrapper.record.modes)  # the same episode as the cached branch
            return dataclasses.replace(hit, wrapper=w, new_sim_steps=0, seconds=time.perf_counter() - t1), True
        bad = bad_chunk(a, w.chunk_length)
        if bad:
            run = _Run(False, int(info_f.get("episode_sim_steps", 0)), 0, info_f, w, bad, time.perf_counter() - t1)
        else:
            o, _, term, trunc, inf = env.step(a)
            start = int(info_f.get("episode_sim_steps", 0))
            if term or trunc:
                ok2, err2 = bool(term), None
            else:
                o, inf, _, ok2, err2, _ = _run_to_end(env, w, o, inf, stop_at_trigger=False)
            steps = int(inf.get("episode_sim_steps", 0))
            run = _Run(ok2, steps, steps - start, inf, w, err2, time.perf_counter() - t1)
        if key is not None:
            cache[key] = run
        return run, False

    rows: list[dict[str, Any]] = []
    first_new = True
    for r in config.rules:
        if r == ORACLE:
            rows.append(_oracle_row(env, w0, instance, config, branch, cache, obs_f, info_f, want_context, common))
        else:
            run, reused = branch(make_rule(r, **bound))
            rows.append(_row(instance, r, seed, run, reused=reused, **common))
        if first_new:  # the prefix's steps and time are counted once, on the first row
            rows[-1]["new_sim_steps"] += prefix
            rows[-1]["seconds"] = round(rows[-1]["seconds"] + prefix_seconds, 3)
            first_new = False
    return rows


def _oracle_row(
    env: Any,
    w0: RecoveryWrapper,
    instance: dict,
    config: EvalConfig,
    branch: Any,
    cache: dict[int, _Run],
    obs_f: Observation,
    info_f: dict,
    want_context: bool,
    common: dict,
) -> dict[str, Any]:
    """Candidate oracle (App. F): every candidate of C_f for W action-only chunks, then nominal to the
    end; succeeds if any candidate does. Per-candidate labels in ``labels`` (C_f order)."""
    t0 = time.perf_counter()
    first, _ = branch(ChosenCandidate(0))
    ctx = first.wrapper.ctx
    assert ctx is not None
    n = len(ctx.candidates)
    runs = [first] + [branch(ChosenCandidate(i))[0] for i in range(1, n)]
    labels = [r.success and r.error is None for r in runs]
    best = labels.index(True) if any(labels) else 0
    win = runs[best]
    new = sum(r.new_sim_steps for r in runs)
    row = _row(
        instance,
        ORACLE,
        config.seed,
        dataclasses.replace(win, new_sim_steps=new, seconds=time.perf_counter() - t0),
        reused=False,
        **common,
    )
    row["success"] = any(labels)
    row["labels"] = labels
    row["candidate_sim_steps"] = [r.sim_steps for r in runs]
    if want_context:
        row["_context"] = oracle_context(ctx, labels, [r.sim_steps for r in runs])
    return row


def oracle_context(ctx: Any, labels: list[bool], steps: list[int]) -> dict[str, np.ndarray]:
    """The recovery context and per-candidate labels as arrays: the learned selector's training
    sample (o_f, H_f, C_f, their encodings in the policy's frozen space; success of each candidate)."""
    pol = ctx.policy
    out: dict[str, np.ndarray] = {
        "f": np.asarray(ctx.f, np.int64),
        "labels": np.asarray(labels, bool),
        "candidate_sim_steps": np.asarray(steps, np.int64),
        "candidate_offsets": np.asarray([c.offset for c in ctx.candidates], np.int64),
        "candidate_indices": np.asarray([c.index for c in ctx.candidates], np.int64),
        "candidate_encodings": ctx.encodings(),
        "obs_encoding": np.asarray(pol.encode(ctx.obs), np.float32),
        "history_encodings": np.stack([np.asarray(pol.encode(o), np.float32) for o in ctx.history]),
    }
    payloads = [c.milestone.payload for c in ctx.candidates]
    if isinstance(payloads[0], dict):  # a dict payload: one array per field (candidate_payloads/<field>)
        for k in payloads[0]:
            out[f"candidate_payloads/{k}"] = np.stack([np.asarray(p[k]) for p in payloads])
    else:
        out["candidate_payloads"] = np.stack([np.asarray(p) for p in payloads])
    for k, v in ctx.obs.items():
        out[f"obs/{k}"] = np.asarray(v)
        out[f"history/{k}"] = np.stack([np.asarray(o[k]) for o in ctx.history])
    return out
