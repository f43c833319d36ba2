"""``RecoveryWrapper``: B2FF inference, paper Algorithm 1 (App. A.2).

    B <- BuildBank(pi, I, o_0, M)                              before any action
    for each decision chunk t:
        observe o_t, update H_t
        if r = 0 and (f <- TriggerIndex(t)) exists:
            C_f <- BuildCandidates(B, f, Delta);  v* <- rule(o_t, H_t, C_f);  r <- W
        if r > 0:  a_t ~ pi(a | I, o_t; v <- v*);  r <- r - 1         action-only mode
        else:      (v_t, a_t) ~ pi(v, a | I, o_t)                       joint mode
        execute a_t

The wrapper is itself a ``protocol.Policy``: ``reset(instruction, seed=, task=)`` then
``step(obs, info) -> (L, 7)`` per decision point. ``record`` holds the episode's bank, f, candidates,
scores, the chosen offset and which mode produced each chunk.
"""

from __future__ import annotations

import copy
import dataclasses
import time
from typing import Any

import numpy as np

from b2ff_policy.bank import BankConfig, FamiliarFutureBank
from b2ff_policy.protocol import (
    ActionChunk,
    ActionPolicy,
    ActsInRecovery,
    ForesightPolicy,
    Observation,
    TaskInfo,
    is_foresight,
    reset_policy,
)
from b2ff_policy.rules import RULES, RecoveryContext, Selection, SelectionRule, make_rule
from b2ff_policy.triggers import Forks, ObservesExecution, Trigger

RELEASES = ("window", "reached")  # RecoveryConfig.release


@dataclasses.dataclass(frozen=True)
class RecoveryConfig:
    """Recovery protocol (paper Sec. 4.1 defaults)."""

    bank: BankConfig = BankConfig()  # M = 12, Delta = {-1, 0, +1, +2, +4}
    window: int = 5  # W: action-only chunks with v* held fixed
    history: int = 4  # |H_f|: observations kept at decision points
    retrigger: bool = False  # may a later trigger start another window? (off = the paper's protocol)
    # when the hold ends: "window" (the paper's: all W chunks) | "reached" (at most W, released at the first
    # decision point where encode(o_t) is within reach_scale x the policy's own one-chunk step at o_f,
    # |encode(v_f) - encode(o_f)| with v_f its foresight: a reached target stops overriding)
    release: str = "window"
    reach_scale: float = 1.0  # with release=reached: "reached" is within this many one-chunk steps

    def validate(self) -> None:
        if self.window < 1 or self.history < 1:
            raise ValueError(f"window and history must be >= 1, got {self.window}, {self.history}")
        if self.release not in RELEASES:
            raise ValueError(f"release {self.release!r} is not one of {', '.join(RELEASES)}")
        if not self.reach_scale > 0:
            raise ValueError(f"reach_scale must be > 0, got {self.reach_scale}")
        if self.bank.spacing < 1:
            raise ValueError(f"bank spacing must be >= 1, got {self.bank.spacing}")
        if self.bank.size < 1 or not self.bank.offsets:
            raise ValueError(f"the bank needs M >= 1 and at least one offset, got {self.bank}")


@dataclasses.dataclass
class EpisodeRecord:
    """What happened in one wrapped episode (for reports, filmstrips and the oracle dataset)."""

    instruction: str = ""
    bank: FamiliarFutureBank | None = None
    modes: list[str] = dataclasses.field(default_factory=list)  # per chunk: "joint" | "action-only"
    recoveries: list[dict[str, Any]] = dataclasses.field(default_factory=list)  # one per window
    bank_seconds: float = 0.0
    policy_seconds: float = 0.0  # time inside the policy's calls (bank, selection, chunks): the rest is simulation
    # with tracing on (``RecoveryWrapper(trace=True)``): one entry per decision point (``--trace``)
    trace: list[dict[str, Any]] | None = None

    @property
    def f(self) -> int | None:
        return self.recoveries[0]["f"] if self.recoveries else None

    @property
    def chosen_offset(self) -> int | None:
        return self.recoveries[0]["offset"] if self.recoveries else None


class RecoveryWrapper:
    """Wrap a frozen ``ForesightPolicy`` with a selection rule and a trigger (Algorithm 1)."""

    def __init__(
        self,
        policy: ForesightPolicy | ActionPolicy,
        rule: SelectionRule,
        trigger: Trigger,
        config: RecoveryConfig | None = None,
        *,
        trace: bool = False,
    ) -> None:
        self.policy, self.rule, self.trigger, self.tracing = policy, rule, trigger, trace
        self.config = config or RecoveryConfig()
        self.config.validate()
        # an actions-only policy (no act / imagine / encode) has no bank: only rules that need no foresight
        self.foresight = is_foresight(policy)
        if not self.foresight:
            check_actions_only(policy, [rule.name])
        self.chunk_length = policy.chunk_length
        self.observes = isinstance(trigger, ObservesExecution)  # checked once: the trigger reads execution
        self.record = EpisodeRecord(trace=[] if trace else None)
        self._reset_state(seed=None)

    def _reset_state(self, seed: int | None) -> None:
        self.t = 0  # decision chunks generated so far
        self.r = 0  # recovery chunks left
        self.fired = False
        self.selection: Selection | None = None
        self.ctx: RecoveryContext | None = None
        self.history: list[Observation] = []
        self.rng = np.random.default_rng(seed)
        # release="reached": (encode(v*), the distance to it that counts as reached), fixed at the entry
        self._reach: tuple[np.ndarray, float] | None = None
        # (t, chunk) of the last decision point, not yet shown to an observing trigger with its result:
        # ``executed`` shows it at once (the chunk the env ran, after any action noise); otherwise the next
        # ``step`` does, with the policy's chunk
        self.pending: tuple[int, ActionChunk] | None = None

    def reset(
        self, instruction: str, *, seed: int | None = None, task: TaskInfo | None = None, rule_seed: int | None = None
    ) -> None:
        """Start an episode; the bank is built from the first observation given to ``step``.

        ``seed`` seeds the policy; ``rule_seed`` the rules' rng (``random``, ``jittered-nominal``), by
        default ``seed``. The harness gives each instance its own (``harness.rule_seed``), the same for
        every rule of that instance (paired design)."""
        t0 = time.perf_counter()
        reset_policy(self.policy, instruction, seed=seed, task=task)
        self.trigger.reset()
        self._reset_state(seed if rule_seed is None else rule_seed)
        self.record = EpisodeRecord(
            instruction=instruction, policy_seconds=time.perf_counter() - t0, trace=[] if self.tracing else None
        )

    def step(self, obs: Observation, info: dict[str, Any] | None = None) -> ActionChunk:
        """The action chunk for this decision point (``info``: the env's last info, for the trigger)."""
        t_call = time.perf_counter()
        self._milestone_index: int | None = None
        try:
            a = self._step(obs, info)
        finally:
            dt = time.perf_counter() - t_call
            self.record.policy_seconds += dt
        if self.observes:
            self.pending = (self.t, a)
        if self.record.trace is not None:  # the policy's chunk (before any draw's action noise)
            entry = {"t": self.t, "mode": self.record.modes[-1], "milestone": self._milestone_index}
            self.record.trace.append(entry | {"seconds": round(dt, 6), "action": np.asarray(a).tolist()})
        return a

    def executed(self, chunk: ActionChunk, obs: Observation, info: dict[str, Any]) -> None:
        """The env ran ``chunk`` (after any action noise) from this decision point and returned (obs, info)
        (``protocol.ReportsExecution``): an observing trigger sees it now, the episode's last chunk included."""
        if self.pending is not None:
            self.pending = (self.pending[0], chunk)
            self._show_trigger(obs, info)

    def _show_trigger(self, obs: Observation, info: dict[str, Any] | None) -> None:
        """Show an observing trigger the last decision point's chunk and its result ``obs`` (once)."""
        if self.pending is not None:
            t, chunk = self.pending
            self.pending = None
            self.trigger.observe(t, chunk, obs, info or {})  # type: ignore[attr-defined]

    def _step(self, obs: Observation, info: dict[str, Any] | None) -> ActionChunk:
        cfg, info = self.config, info or {}
        if self.t == 0 and self.observes:  # the episode's first observation
            self.trigger.observe(0, None, obs, info)  # type: ignore[attr-defined]
        self._show_trigger(obs, info)
        if self.t == 0 and self.foresight:  # BuildBank from the clean o_0, before the first action
            t0 = time.perf_counter()
            self.record.bank = FamiliarFutureBank.build(self.policy, obs, cfg.bank.size)  # type: ignore[arg-type]
            self.record.bank_seconds = time.perf_counter() - t0
        self.t += 1
        self.history = (self.history + [obs])[-cfg.history :]
        if self.r == 0 and (not self.fired or cfg.retrigger):
            f = self.trigger.index(self.t, obs, info)
            if f is not None and (not self.fired or f != self.record.recoveries[-1]["f"]):
                self._enter_recovery(f, obs)
        if self.r > 0 and self._reached(obs):  # release="reached": the held target is reached
            self.record.recoveries[-1]["released"] = cfg.window - self.r
            self.r = 0
        if self.r > 0:
            assert self.selection is not None and self.ctx is not None
            k = cfg.window - self.r
            v = self.rule.chunk_milestone(self.selection, k, obs, self.ctx)
            a = self.policy.act(obs, v)  # type: ignore[union-attr]
            self._milestone_index = v.index
            self.r -= 1
            self.record.modes.append("action-only")
        elif self.fired and isinstance(self.policy, ActsInRecovery):  # a policy of its own in recovery
            _, a = self.policy.predict_recovering(obs)
            self.record.modes.append("joint")
        else:
            _, a = self.policy.predict(obs)
            self.record.modes.append("joint")
        return a

    def _reached(self, obs: Observation) -> bool:
        """release="reached": after at least one held chunk, encode(o_t) within the reach of v* (the
        policy's one-chunk step at o_f times ``reach_scale``, fixed when recovery starts)."""
        if self.config.release != "reached" or self.r == self.config.window or self._reach is None:
            return False
        v, reach = self._reach
        z = np.asarray(self.policy.encode(obs), np.float64)  # type: ignore[union-attr]
        return bool(np.linalg.norm(z - v) <= reach)

    def would_trigger(self, obs: Observation, info: dict[str, Any] | None = None) -> bool:
        """Whether ``step(obs, info)`` would enter recovery now (no state changes; triggers answer the
        same when asked twice at one decision point). The harness branches every rule from here."""
        self._show_trigger(obs, info)  # what step would show it first (once): the same answer either way
        if self.t == 0 or self.r > 0 or (self.fired and not self.config.retrigger):
            return False
        f = self.trigger.index(self.t + 1, obs, info or {})
        return f is not None and (not self.fired or f != self.record.recoveries[-1]["f"])

    def fork(self, rule: SelectionRule) -> RecoveryWrapper:
        """A copy of this episode's wrapper state (bank, history, counters, rng, record) that continues
        with ``rule``: shared-prefix branching. The policy object is shared, so forking is exact only for
        policies whose calls do not change their state (``deterministic``); a stateful trigger is copied
        (``triggers.Forks``), a stateless one shared."""
        w = RecoveryWrapper.__new__(RecoveryWrapper)
        w.policy, w.rule, w.trigger, w.config, w.chunk_length, w.foresight, w.tracing = (
            self.policy,
            rule,
            self.trigger.fork() if isinstance(self.trigger, Forks) else self.trigger,
            self.config,
            self.chunk_length,
            self.foresight,
            self.tracing,
        )
        w.t, w.r, w.fired, w._reach = self.t, self.r, self.fired, self._reach
        w.selection, w.ctx = copy.copy(self.selection), copy.copy(self.ctx)
        w.history = list(self.history)
        w.observes, w.pending = self.observes, self.pending
        w.rng = np.random.default_rng()
        w.rng.bit_generator.state = copy.deepcopy(self.rng.bit_generator.state)
        rec = self.record
        bank = None
        if rec.bank is not None:  # tail extension appends to the milestone list: each branch its own
            bank = copy.copy(rec.bank)
            bank.milestones = list(rec.bank.milestones)
        w.record = EpisodeRecord(
            rec.instruction,
            bank,
            list(rec.modes),
            copy.deepcopy(rec.recoveries),
            rec.bank_seconds,
            trace=None if rec.trace is None else list(rec.trace),
        )
        return w

    def _enter_recovery(self, f: int, obs: Observation) -> None:
        bank = self.record.bank
        t0 = time.perf_counter()
        b = self.config.bank
        cands = bank.candidates(f, b.offsets, b.spacing) if self.rule.uses_bank and bank is not None else []
        ctx = RecoveryContext(self.policy, f, obs, list(self.history), cands, self.rng)
        sel = self.rule.select(ctx)
        self.fired = True
        entry: dict[str, Any] = {
            "f": f,
            "t": self.t,
            "rule": self.rule.name,
            "candidate_indices": [c.index for c in cands],
            "candidate_offsets": [c.offset for c in cands],
            "chosen": sel.candidate,
            "offset": cands[sel.candidate].offset if sel.candidate is not None else None,
            "scores": sel.scores,
            "recovering": sel.milestone is not None,
            "abstained": sel.abstained,
            "select_seconds": time.perf_counter() - t0,
        }
        self.record.recoveries.append(entry)
        if sel.milestone is None:  # no-fix: stay nominal
            return
        self.selection, self.ctx, self.r = sel, ctx, self.config.window
        if self.config.release == "reached":  # the policy's own one-chunk step at o_f: the reach of v*
            p: Any = self.policy
            z = np.asarray(p.encode(obs), np.float64)
            reach = self.config.reach_scale * float(np.linalg.norm(np.asarray(p.encode(p.predict(obs)[0])) - z))
            self._reach = (np.asarray(p.encode(sel.milestone), np.float64), reach)
            entry["reach"] = reach
            entry["released"] = None


def needs_foresight(rule: Any) -> bool:
    """Whether a rule (object or registered name) needs the foresight protocol (a bank, ``act``, ``encode``);
    undeclared: it does. ``no-fix`` does not: any actions-only policy runs it."""
    if isinstance(rule, str):
        rule = make_rule(rule)
    return bool(getattr(rule, "needs_foresight", True))


def check_actions_only(policy: Any, rules: list[str]) -> None:
    """One clear error when an actions-only ``policy`` is asked for rules that need a bank."""
    bad = [r for r in rules if needs_foresight(r)]
    if bad:
        can = [r for r in RULES if not needs_foresight(r)]
        raise ValueError(
            f"{type(policy).__name__} is an actions-only policy (no act / imagine / milestone_from_obs / encode, "
            f"so no familiar-future bank): it cannot run {', '.join(bad)}; it can run {', '.join(can)}"
        )
