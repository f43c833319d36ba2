"""Evaluation harness: (policy, rules) over failure instances, paired (paper Sec. 4.1, App. F).

Per instance, *shared-prefix branching* (the default for a deterministic policy) runs the nominal
prefix once, up to the decision point where the trigger fires, snapshots the env and the wrapper, and
branches every rule from that exact state (a paired design: all rules meet the same failure state).
Rules that hold one candidate of C_f fixed for the window (``holds_selection``) and pick the same
candidate produce the same episode, so each candidate's branch runs once and is shared, also with the
candidate oracle (paper App. F: run every candidate, succeed if any does), whose per-candidate labels
are the counterfactual supervision of the learned selector (``oracle_data.oracle_context``).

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
from collections.abc import Sequence
from typing import Annotated, Any

from b2ff_gym.flags import shown_default
from b2ff_gym.instances import failure_of
from b2ff_gym.physics import PHYSICS
from b2ff_gym.snapshot import find_snapshotable
from b2ff_policy.draws import DRAW_FROM, ActionNoise, draw_seed
from b2ff_policy.entry_cache import Entry, EntryCache, apply_wrapper_state, cacheable, wrapper_state
from b2ff_policy.oracle_data import oracle_context
from b2ff_policy.protocol import (
    ForesightPolicy,
    Observation,
    capabilities,
    check_observations,
    is_foresight,
)
from b2ff_policy.recovery import RecoveryConfig, RecoveryWrapper, check_actions_only
from b2ff_policy.rollout import Episode, EpisodeHooks, check_chunk_length, run_episode, start_episode
from b2ff_policy.rules import RULES, NoFix, SelectionRule, make_rule, rule_options
from b2ff_policy.selector.rule import selector_path
from b2ff_policy.triggers import ReportsValues, Trigger, make_trigger, trigger_options

BRANCHING = ("auto", "on", "off")
PHYSICS_FROM = ("start", "trigger")


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """What one harness run compares, and under which recovery protocol."""

    # registered rule names (rules.RULES); empty: every one, the oracle last
    rules: Annotated[tuple[str, ...], shown_default("every rule")] = ()
    trigger: str = "controlled"  # registered trigger name (triggers.TRIGGERS)
    # the online trigger's calibration dir (b2ff calibrate-trigger; default: the shipped one, if it was
    # calibrated for this policy)
    trigger_calibration: str | None = None
    # the metrics the online trigger ORs instead of the suite's enabled set
    trigger_metrics: Annotated[tuple[str, ...], shown_default("the suite's")] = ()
    trigger_delay: int | None = None  # the delayed trigger's env steps after the injection (default: its own)
    recovery: RecoveryConfig = RecoveryConfig()  # M, Delta, W, history (paper Sec. 4.1)
    seed: int = 0  # the policy's seed and, with the instance id, the rules' rng (rule_seed)
    branching: str = "auto"  # shared-prefix branching: auto (on for a deterministic policy) | on | off
    # the learned rules' selectors: a selector dir (both rules), a select-selector output (one dir per rule
    # inside), or b2ff=DIR b2ff-abstain=DIR; default: the shipped one if made for this policy, else
    # runs/selector_select/<rule> if that was
    selector: Annotated[tuple[str, ...], shown_default("shipped, else runs/selector_select")] = ()
    draws: int = 1  # K runs per instance: draw 0 is the run without noise, draws j > 0 add action noise
    draw_sigma: float = 1e-3  # sigma of the N(0, sigma^2) added to each executed action in draws j > 0
    # where that noise starts: trigger (the controlled trigger's decision point: the failure context is
    # the same in every draw) | start (the first step: each draw is a context of its own)
    draw_from: str = "trigger"
    # write trace.jsonl: one line per decision point of every row (chunk index, mode, milestone index,
    # latency, the policy's chunk); `b2ff trace-summary` reads it (rows carry it as "_trace", not stored)
    trace: bool = False
    # the simulator's physics: exact (bitwise LIBERO's) | split (one forward per substep, ~2x faster; the
    # same physics and control law, not the same bits: README "Physics")
    physics: str = "exact"
    # where that physics starts: start (the whole episode) | trigger (the shared prefix, injection included,
    # runs exact and every branch from its recovery entry runs --physics: split validated against exact
    # labels on identical failure states)
    physics_from: str = "start"
    # the recovery-entry cache's directory (b2ff_policy.entry_cache): each shared prefix is stored once
    # and every later run of the same instance, policy and protocol branches from it (None: off)
    entry_cache: str | None = None

    def env_physics(self) -> str:
        """The physics an env for this config is made with (the prefix's, with ``physics_from=trigger``)."""
        return "exact" if self.physics_from == "trigger" else self.physics

    def rule_names(self) -> tuple[str, ...]:

        return tuple(self.rules) or tuple(RULES)

    def validate(self) -> None:
        """Unknown names and values raise here, before any episode runs."""
        if self.branching not in BRANCHING:
            raise ValueError(f"branching {self.branching!r} is not one of {', '.join(BRANCHING)}")
        if self.draws < 1:
            raise ValueError(f"draws must be >= 1, got {self.draws}")
        if not self.draw_sigma >= 0:
            raise ValueError(f"draw_sigma must be >= 0, got {self.draw_sigma}")
        if self.draw_from not in DRAW_FROM:
            raise ValueError(f"draw_from {self.draw_from!r} is not one of {', '.join(DRAW_FROM)}")
        if self.physics not in PHYSICS:
            raise ValueError(f"physics {self.physics!r} is not one of {', '.join(PHYSICS)}")
        if self.physics_from not in PHYSICS_FROM:
            raise ValueError(f"physics_from {self.physics_from!r} is not one of {', '.join(PHYSICS_FROM)}")
        if self.physics_from == "trigger" and self.branching == "off":
            raise ValueError("physics_from='trigger' switches physics at the shared prefix's end: it needs branching")
        for r in self.rule_names():
            make_rule(r)
        make_trigger(self.trigger, **self.trigger_options())
        self.recovery.validate()

    def trigger_options(self) -> dict[str, Any]:
        """What the configured trigger takes of the trigger options (the online one: calibration, metrics)."""
        return trigger_options(
            self.trigger,
            calibration=self.trigger_calibration,
            metrics=tuple(self.trigger_metrics) or None,
            delay_steps=self.trigger_delay,
        )

    def make_trigger(self, bound: dict[str, Any]) -> Trigger:
        return make_trigger(self.trigger, **bound, **self.trigger_options())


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


class _PauseAtTrigger(EpisodeHooks):
    """Stops the shared prefix at the decision point where the trigger would fire."""

    def __init__(self, w: RecoveryWrapper) -> None:
        self.w = w

    def pause(self, obs: Observation, info: dict[str, Any]) -> bool:
        return self.w.would_trigger(obs, info)


class _SharedBranch(EpisodeHooks):
    """Cuts a branch after its first chunk when a branch of the same draw holding the same candidate
    already ran (the cache is keyed by (draw, candidate): draws differ after the trigger)."""

    def __init__(self, w: RecoveryWrapper, cache: dict[tuple[int, int], _Run], draw: int) -> None:
        self.w, self.cache, self.draw, self.key, self.first = w, cache, draw, None, True

    def on_chunk(self, chunk: Any, obs: Observation, info: dict[str, Any]) -> bool:
        if not self.first:
            return False
        self.first = False
        held = _held_candidate(self.w)
        self.key = None if held is None else (self.draw, held)
        return self.key is not None and self.key in self.cache


NOMINAL = -1  # the branch key of a rule that chose to stay nominal at the trigger (no-fix, an abstention)


def _held_candidate(w: RecoveryWrapper) -> int | None:
    """The position in C_f of the candidate ``w``'s rule holds for the whole window, if it does;
    ``NOMINAL`` when the rule decided not to recover (no-fix, or b2ff-abstain abstaining): the same
    episode as the no-fix branch, so it is run once and shared."""
    sel = w.selection
    if sel is None:
        rec = w.record.recoveries
        stays = rec and not rec[-1]["recovering"] and not w.config.retrigger  # a later window would differ
        return NOMINAL if stays else None
    return sel.candidate if w.rule.holds_selection else None


def _run(ep: Episode, w: RecoveryWrapper, t0: float) -> _Run:
    return _Run(ep.success, ep.sim_steps, ep.new_sim_steps, ep.info, w, ep.error, time.perf_counter() - t0)


def _row(instance: dict[str, Any], rule: str, seed: int, run: _Run, draw: int = 0, **extra: Any) -> dict[str, Any]:
    rec = run.wrapper.record
    fail = run.info.get("failure") or {}
    first = rec.recoveries[0] if rec.recoveries else None
    sel = getattr(run.wrapper.rule, "selector_sha", None)  # the learned rules: which selector chose
    if sel is not None:
        extra = {**extra, "selector_sha": sel}
    if rec.trace is not None:
        extra = {**extra, "_trace": rec.trace}
    trig = run.wrapper.trigger
    if isinstance(trig, ReportsValues):  # the online trigger: per-chunk metric values, for offline sweeps
        extra = {
            **extra,
            "trigger": trig.name,
            "recovery_entry": run.info.get("recovery_entry"),
            "trigger_sha": getattr(trig, "calibration_sha", None),
            "trigger_values": trig.values(),
        }
    if "physics" in run.info:  # a B2FF env says which physics ran the episode's end
        extra = {**extra, "physics": run.info["physics"]}
    if fail.get("injected") and "applied" in fail:  # what the injection did (measured from sim poses)
        extra = {**extra, "applied": fail["applied"], "rejected_attempts": len(fail.get("attempts") or [])}
    ftype, fbin = failure_of(instance)
    return {
        "instance": instance["id"],
        "suite": instance["suite"],
        "task_id": instance["task_id"],
        "type": ftype,
        "bin": fbin,
        "rule": rule,
        "seed": seed,
        "draw": draw,
        "success": run.success and run.error is None,
        "injected": bool(fail.get("injected")),
        "sim_steps": run.sim_steps,
        "new_sim_steps": run.new_sim_steps,
        "f": rec.f,
        "chosen_offset": rec.chosen_offset,
        "chosen_index": first["candidate_indices"][first["chosen"]] if first and first["chosen"] is not None else None,
        "candidate_indices": first["candidate_indices"] if first else None,
        "scores": first["scores"] if first else None,
        "abstained": first.get("abstained", False) if first else None,
        "modes": "".join("j" if m == "joint" else "a" for m in rec.modes),
        "bank_seconds": round(rec.bank_seconds, 4),
        "select_seconds": round(first["select_seconds"], 5) if first else None,
        "seconds": round(run.seconds, 3),
        # of which inside the policy's calls (a remote policy: the round trips too); the rest is simulation
        "policy_seconds": round(rec.policy_seconds, 4),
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


def reset_episode(
    env: Any, w: RecoveryWrapper, instance: dict[str, Any], seed: int, policy_seed: int | None = None
) -> tuple[Observation, dict]:
    """Reset ``env`` to ``instance`` and ``w`` for it (policy seed, task metadata, the rules' rng)."""
    return start_episode(
        env,
        w,
        instance_options(instance),
        seed=seed,
        policy_seed=policy_seed,
        rule_seed=rule_seed(seed, instance["id"]),
    )


@dataclasses.dataclass(frozen=True)
class _Draw:
    """How draw ``j`` of one instance differs from draw 0: action noise, or (a policy not declared
    deterministic) the policy's seed."""

    j: int
    noise: ActionNoise | None  # None: no action noise (draw 0 of a seed-drawn policy, or seed draws)
    policy_seed: int | None  # None: the run's seed

    @staticmethod
    def of(j: int, instance: dict[str, Any], config: EvalConfig, noisy: bool) -> _Draw:
        if noisy:
            return _Draw(j, ActionNoise(config.seed, instance["id"], j, config.draw_sigma, config.draw_from), None)
        return _Draw(j, None, None if j == 0 else draw_seed(config.seed, j))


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
    env: Any,
    policy: ForesightPolicy,
    instance: dict[str, Any],
    config: EvalConfig,
    *,
    want_context: bool = False,
    draws: Sequence[int] | None = None,
) -> list[dict[str, Any]]:
    """One row per (draw, rule of ``config.rules``) for one instance (env made with ``inject=True,
    action_chunk=L``); ``draws`` default ``range(config.draws)``, rows ordered by draw, then rule.

    With ``want_context`` the row of a rule that needs the snapshot (the candidate oracle) carries
    ``"_context"``: the recovery context and labels as arrays (``oracle_data.oracle_context``), for the caller to
    store; it is not JSON.
    """
    bound = {"policy": policy, "suite": instance.get("suite")}
    # unknown names fail before any episode
    rules = {
        r: make_rule(r, **bound, **rule_options(r, selector=selector_path(config.selector, r)))
        for r in config.rule_names()
    }
    if not is_foresight(policy):
        check_actions_only(policy, list(rules))
    check_chunk_length(env, policy)
    check_observations(policy, env)
    branched, _ = branching_mode(policy, env, config.branching)
    if config.physics_from == "trigger" and not branched:
        raise ValueError("physics_from='trigger' branches from the prefix's recovery entry: it needs a branched run")
    offline = [r for r, rule in rules.items() if getattr(rule, "needs_snapshot", False)]
    if offline:
        find_snapshotable(env)  # the oracle branches from the failure snapshot: say so before running
    noisy = capabilities(policy).deterministic  # else the draws come from the policy's seeds
    ds = [_Draw.of(j, instance, config, noisy) for j in (range(config.draws) if draws is None else draws)]
    if not branched:
        rows = [_unbranched(env, policy, instance, config, r, bound, d) for d in ds for r in rules if r not in offline]
        if offline:  # the oracle branches from the failure snapshot in any case
            rows += _branched(env, policy, instance, config, {r: rules[r] for r in offline}, want_context, ds)
        order = {r: i for i, r in enumerate(rules)}
        return sorted(rows, key=lambda row: (row["draw"], order[row["rule"]]))
    return _branched(env, policy, instance, config, rules, want_context, ds)


def run_recovery_episode(
    env: Any, wrapper: RecoveryWrapper, instance: dict[str, Any], *, seed: int = 0, draw: _Draw | None = None
) -> dict:
    """One instance, start to end, with an already-built wrapper (no branching); one row (of ``draw``,
    default draw 0)."""
    d = draw or _Draw(0, None, None)
    t0 = time.perf_counter()
    obs, info = reset_episode(env, wrapper, instance, seed, d.policy_seed)
    run = _run(run_episode(env, wrapper, obs, info, noise=d.noise), wrapper, t0)
    return _row(instance, wrapper.rule.name, seed, run, d.j, branched=False, prefix_sim_steps=0, reused=False)


def _unbranched(
    env: Any, policy: ForesightPolicy, instance: dict, config: EvalConfig, rule: str, bound: dict, draw: _Draw
) -> dict:
    made = make_rule(rule, **bound, **rule_options(rule, selector=selector_path(config.selector, rule)))
    w = RecoveryWrapper(policy, made, config.make_trigger(bound), config.recovery, trace=config.trace)
    return {**run_recovery_episode(env, w, instance, seed=config.seed, draw=draw), "rule": rule}


def _branched(
    env: Any,
    policy: ForesightPolicy,
    instance: dict,
    config: EvalConfig,
    rules: dict[str, SelectionRule],
    want_context: bool,
    draws: Sequence[_Draw],
) -> list[dict]:
    """Every rule of every draw from the failure state. The nominal prefix runs once and its failure
    snapshot serves every draw when no draw would have perturbed it (action noise from the trigger);
    otherwise (``draw_from=start``, seed draws, a trigger later than the injection) each draw runs its own."""
    bound = {"policy": policy, "suite": instance.get("suite")}
    cache: dict[tuple[int, int], _Run] = {}  # (draw, candidate position in C_f) -> its branch
    use_cache = config.entry_cache and cacheable(config) is None  # a stateful trigger runs its prefixes
    entries = EntryCache(config.entry_cache, policy, config, env) if use_cache else None
    shared: _Prefix | None = None
    rows: list[dict[str, Any]] = []
    for d in draws:
        if shared is not None:
            pre, fresh = shared, False
        else:
            pre, fresh, every = _draw_prefix(env, policy, instance, config, bound, d, entries)
            if every:
                shared = pre  # no draw perturbs this prefix: every draw starts from its snapshot
        rows += _draw_rows(env, instance, config, rules, want_context, d, pre, fresh, cache)
    return rows


def _draw_prefix(
    env: Any, policy: ForesightPolicy, instance: dict, config: EvalConfig, bound: dict, d: _Draw, entries: Any
) -> tuple[_Prefix, bool, bool]:
    """(prefix, fresh, shared): draw ``d``'s prefix from the recovery-entry cache, or run (and stored there);
    ``shared``: every draw of the instance starts from it."""
    hit = entries.get(instance, d, config.physics) if entries is not None else None
    if hit is not None:
        return _cached_prefix(env, policy, instance, config, bound, d, hit), False, hit.shared
    pre = _prefix(env, policy, instance, config, bound, d)
    reusable = d.noise is not None and not d.noise.used
    if entries is not None and (reusable or d.noise is None or d.noise.start == "start"):
        entry = Entry(pre.snap, pre.ep, wrapper_state(pre.w0), pre.new_sim_steps, pre.seconds, reusable)
        entries.put(instance, d, entry)
    return pre, True, reusable


@dataclasses.dataclass
class RecoveryEntry:
    """An instance's recovery entry in one draw (App. B.1): the env restored to the decision point where the
    controlled trigger fires, o_f and the env's info there, and a no-fix wrapper that continues from it."""

    wrapper: RecoveryWrapper  # the prefix's wrapper forked with no-fix: its next ``step`` enters recovery
    obs: Observation
    info: dict[str, Any]
    noise: ActionNoise | None  # the draw's action noise (None: draw 0, or seed draws)
    new_sim_steps: int  # the prefix's sim steps run here (0: from the cache)
    cached: bool


def recovery_entry(
    env: Any, policy: ForesightPolicy, instance: dict[str, Any], config: EvalConfig, draw: int = 0
) -> RecoveryEntry | None:
    """Draw ``draw`` of ``instance`` at its recovery entry, as every branched rule of a board starts (from
    ``config.entry_cache`` where it holds the entry, else run and stored there); None when the episode ended
    before the trigger fired (the failure was not injected under the policy). ``env`` is left restored there."""
    bound = {"policy": policy, "suite": instance.get("suite")}
    branched, why = branching_mode(policy, env, config.branching)
    if not branched:
        raise ValueError(f"a recovery entry needs a branched run ({why})")
    d = _Draw.of(draw, instance, config, capabilities(policy).deterministic)
    use_cache = config.entry_cache and cacheable(config) is None
    entries = EntryCache(config.entry_cache, policy, config, env) if use_cache else None
    pre, fresh, _ = _draw_prefix(env, policy, instance, config, bound, d, entries)
    if pre.snap is None:
        return None
    find_snapshotable(env).restore(pre.snap)
    w = pre.w0.fork(NoFix())
    obs, info = copy.deepcopy(pre.ep.obs), copy.deepcopy(pre.ep.info)
    return RecoveryEntry(w, obs, info, d.noise, pre.new_sim_steps if fresh else 0, pre.cached)


def recovery_row(
    instance: dict[str, Any], rule: str, seed: int, ep: Episode, w: RecoveryWrapper, draw: int = 0, **extra: Any
) -> dict[str, Any]:
    """A board row (``episodes.jsonl``'s fields) for an episode run from a recovery entry by other code (the
    RL recovery envs)."""
    run = _Run(ep.success, ep.sim_steps, ep.new_sim_steps, ep.info, w, ep.error, 0.0)
    return _row(instance, rule, seed, run, draw, branched=True, **extra)


@dataclasses.dataclass
class _Prefix:
    """The nominal episode up to the decision point where the trigger fires, and its failure snapshot."""

    w0: RecoveryWrapper
    ep: Episode
    snap: Any  # None when the episode ended before the trigger fired
    new_sim_steps: int
    seconds: float
    cached: bool = False  # from the recovery-entry cache (nothing of it ran in this call)


def _prefix(env: Any, policy: ForesightPolicy, instance: dict, config: EvalConfig, bound: dict, d: _Draw) -> _Prefix:
    t0 = time.perf_counter()
    w0 = RecoveryWrapper(policy, NoFix(), config.make_trigger(bound), config.recovery, trace=config.trace)
    senv = find_snapshotable(env)
    if config.physics_from == "trigger":
        _set_physics(senv, "exact")
    obs, info = reset_episode(env, w0, instance, config.seed, d.policy_seed)
    pre = run_episode(env, w0, obs, info, hooks=_PauseAtTrigger(w0), noise=d.noise)
    if pre.paused and config.physics_from == "trigger":  # the branches run --physics from here
        _set_physics(senv, config.physics)
    snap = senv.snapshot() if pre.paused else None
    return _Prefix(w0, pre, snap, pre.new_sim_steps, time.perf_counter() - t0)


def _cached_prefix(
    env: Any, policy: ForesightPolicy, instance: dict, config: EvalConfig, bound: dict, d: _Draw, hit: Entry
) -> _Prefix:
    """The prefix from the recovery-entry cache: the env and the wrapper (with the policy) reset exactly as
    the prefix began, then the wrapper's state at its end put back; branches restore ``hit.snap``."""
    w0 = RecoveryWrapper(policy, NoFix(), config.make_trigger(bound), config.recovery, trace=config.trace)
    if config.physics_from == "trigger":
        _set_physics(find_snapshotable(env), "exact")
    reset_episode(env, w0, instance, config.seed, d.policy_seed)
    apply_wrapper_state(w0, hit.wrapper)
    if hit.snap is not None and config.physics_from == "trigger":
        _set_physics(find_snapshotable(env), config.physics)
    return _Prefix(w0, hit.ep, hit.snap, hit.new_sim_steps, 0.0, cached=True)


def _set_physics(env: Any, physics: str) -> None:
    set_physics = getattr(env, "set_physics", None)  # B2FFLiberoEnv; a fake env runs its one physics
    if set_physics is None:
        raise TypeError(f"{type(env).__name__} has no set_physics(): physics_from='trigger' needs a B2FF env")
    set_physics(physics)


def _draw_rows(
    env: Any,
    instance: dict,
    config: EvalConfig,
    rules: dict[str, SelectionRule],
    want_context: bool,
    d: _Draw,
    pre: _Prefix,
    fresh: bool,
    cache: dict[tuple[int, int], _Run],
) -> list[dict]:
    """One draw's rows from its prefix; a ``fresh`` prefix's steps and time count on its first row."""
    seed = config.seed
    common = {"branched": True, "prefix_sim_steps": pre.new_sim_steps} | ({"entry_cached": True} if pre.cached else {})
    prefix = pre.new_sim_steps if fresh else 0
    if pre.snap is None:  # the episode ended before the trigger fired: every rule's episode is this one
        run = _run(pre.ep, pre.w0, 0.0)
        run.seconds = pre.seconds if fresh else 0.0
        out = []
        for i, (r, rule) in enumerate(rules.items()):
            row = _row(
                instance, r, seed, dataclasses.replace(run, new_sim_steps=prefix if i == 0 else 0), d.j, **common
            )
            reused = i > 0 or not fresh
            out.append({**row, "reused": reused, "labels": [] if getattr(rule, "needs_snapshot", False) else None})
        return out
    senv = find_snapshotable(env)
    obs_f, info_f = pre.ep.obs, pre.ep.info

    def branch(rule: SelectionRule) -> tuple[_Run, bool]:
        """``rule``'s episode from the failure state (its first step enters recovery: the rule selects)."""
        t1 = time.perf_counter()
        senv.restore(pre.snap)
        w = pre.w0.fork(rule)
        hook = _SharedBranch(w, cache, d.j)
        ep = run_episode(env, w, copy.deepcopy(obs_f), copy.deepcopy(info_f), hooks=hook, noise=d.noise)
        if ep.cut:  # the same episode as the cached branch
            hit = cache[hook.key]  # type: ignore[index]
            w.record.modes = list(hit.wrapper.record.modes)
            w.record.trace = None if hit.wrapper.record.trace is None else list(hit.wrapper.record.trace)
            return dataclasses.replace(hit, wrapper=w, new_sim_steps=0, seconds=time.perf_counter() - t1), True
        held = _held_candidate(w)  # first chunk invalid: selected all the same
        key = hook.key if not hook.first else (None if held is None else (d.j, held))
        run = _run(ep, w, t1)
        if key is not None:
            cache[key] = run
        return run, False

    rows: list[dict[str, Any]] = []
    for r, rule in rules.items():
        if getattr(rule, "needs_snapshot", False):
            rows.append(_offline_row(instance, r, rule, config, branch, want_context, common, d.j))
        else:
            run, reused = branch(rule)
            rows.append(_row(instance, r, seed, run, d.j, reused=reused, **common))
        if len(rows) == 1:  # the prefix's steps and time are counted once, on the first row
            rows[-1]["new_sim_steps"] += prefix
            rows[-1]["seconds"] = round(rows[-1]["seconds"] + (pre.seconds if fresh else 0.0), 3)
            rows[-1]["policy_seconds"] = round(
                rows[-1]["policy_seconds"] + (pre.w0.record.policy_seconds if fresh else 0.0), 4
            )
    return rows


def _offline_row(
    instance: dict, name: str, rule: Any, config: EvalConfig, branch: Any, want_context: bool, common: dict, draw: int
) -> dict[str, Any]:
    """A rule that needs the snapshot (the candidate oracle, App. F): one branch per candidate of C_f
    (``rule.branches``), combined by ``rule.outcome``. Per-candidate labels in ``labels`` (C_f order)."""
    t0 = time.perf_counter()
    first_rule, *_ = rule.branches(1)
    first, _ = branch(first_rule)
    ctx = first.wrapper.ctx
    assert ctx is not None
    runs = [first] + [branch(b)[0] for b in rule.branches(len(ctx.candidates))[1:]]
    labels = [r.success and r.error is None for r in runs]
    success, shown = rule.outcome(labels)
    new = sum(r.new_sim_steps for r in runs)
    run = dataclasses.replace(runs[shown], new_sim_steps=new, seconds=time.perf_counter() - t0)
    row = _row(instance, name, config.seed, run, draw, reused=False, **common)
    row["success"] = success
    row["labels"] = labels
    row["candidate_sim_steps"] = [r.sim_steps for r in runs]
    if want_context:
        row["_context"] = oracle_context(ctx, labels, [r.sim_steps for r in runs])
    return row
