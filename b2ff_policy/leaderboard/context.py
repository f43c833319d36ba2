"""One board run's context: what travels together from the config to the rows, worked out once.

``open_run(cfg)`` parses the policy spec, picks the suites and instances, finds each learned rule's selector
(``find_selector``, once per rule and suite), adds the rows of another trigger and reads the finished rows;
``RunContext`` then makes each suite's policy and its fingerprint at most once, and hashes each selector
once, for the resume checks, the provenance record and the jobs."""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from pathlib import Path
from typing import Any

from b2ff_gym.instances import load_instances
from b2ff_gym.jobs import load_done
from b2ff_gym.suites import get_suite
from b2ff_policy.harness import EvalConfig
from b2ff_policy.leaderboard.config import LeaderboardConfig, balanced, default_suites, per_suite_n
from b2ff_policy.leaderboard.resume import finished
from b2ff_policy.policies import PolicySpec, fingerprint, make_policy
from b2ff_policy.protocol import is_foresight
from b2ff_policy.recovery import check_actions_only, needs_foresight
from b2ff_policy.rules import is_deployable
from b2ff_policy.runs import row_key
from b2ff_policy.selector.rule import (
    LEARNED,  # the rules that need a selector made for the policy
    find_selector,
    selector_path,
    selector_sha,
)
from b2ff_policy.triggers import CONTROLLED, parse_rule_label, rule_label

ROWS = "episodes.jsonl"


@dataclasses.dataclass
class RunContext:
    """A board run: its config, suites, instances, rules and finished rows; the policies, fingerprints and
    selector hashes made on first use and kept."""

    cfg: LeaderboardConfig
    spec: PolicySpec
    suites: list[str]
    labels: dict[str, str]  # suite -> the policy's name in the rows
    insts: dict[str, list[dict[str, Any]]]  # suite -> the board's instances
    rules: tuple[str, ...]  # row labels: the rules, then rule@trigger under another trigger
    offline: tuple[str, ...]  # the rules run offline (the oracle): their labels are stored as HDF5
    eval: EvalConfig  # cfg.eval with the rules that run
    selectors: dict[str, dict[str, Path]]  # learned rule -> suite -> its selector dir
    done: dict[tuple, dict[str, Any]]  # the finished rows read at the start
    notes: list[str] = dataclasses.field(default_factory=list)
    _policies: dict[str, Any] = dataclasses.field(default_factory=dict, repr=False)
    _fingerprints: dict[str, dict[str, Any]] = dataclasses.field(default_factory=dict, repr=False)

    @property
    def rows_path(self) -> Path:
        return self.cfg.out / ROWS

    def policy(self, suite: str) -> Any:
        """The suite's policy, made once (the workers make their own)."""
        if suite not in self._policies:
            self._policies[suite] = make_policy(self.spec, suite)
        return self._policies[suite]

    def fingerprint(self, suite: str) -> dict[str, Any]:
        """The suite's policy fingerprint, computed once."""
        if suite not in self._fingerprints:
            self._fingerprints[suite] = fingerprint(self.policy(suite))
        return self._fingerprints[suite]

    @functools.cached_property
    def selector_shas(self) -> dict[str, dict[str, str]]:
        """Learned rule -> suite -> its selector's sha (rows carry it)."""
        return {r: {s: selector_sha(d) for s, d in by.items()} for r, by in self.selectors.items()}

    @property
    def draws(self) -> range:
        return range(self.cfg.eval.draws)

    @property
    def per_draw_contexts(self) -> bool:
        """Noise from the start moves each draw's failure context: a label sample per draw."""
        return self.cfg.eval.draw_from == "start"

    @property
    def oracle_draws(self) -> range:
        """The draws the oracle runs in (``--oracle-draws``: all of them; else draw 0)."""
        return self.draws if self.cfg.oracle_draws else range(1)

    def draws_of(self, label: str) -> range:
        return self.draws if is_deployable(parse_rule_label(label)[0]) else self.oracle_draws

    def key(self, suite: str, instance: str, rule: str, draw: int) -> tuple:
        """A row's key (``runs.row_key``)."""
        return (self.labels[suite], instance, rule, self.cfg.eval.seed, draw)


def open_run(cfg: LeaderboardConfig) -> RunContext:
    """The run of ``cfg``: validated, its selectors found (or the learned rules left out with a note), its
    finished rows read."""
    cfg.validate()
    spec = PolicySpec.parse(cfg.policy)
    suites = [get_suite(s).name for s in cfg.suites] or default_suites(spec)
    if not suites:
        raise FileNotFoundError("no shipped reference checkpoint: pass --suites and --policy")
    policies: dict[str, Any] = {}

    def policy_of(s: str) -> Any:
        if s not in policies:
            policies[s] = make_policy(spec, s)
        return policies[s]

    rules, notes, selectors = with_selectors(cfg, policy_of, suites, cfg.eval.rule_names())
    n = per_suite_n(cfg.n, len(suites))
    ecfg = dataclasses.replace(cfg.eval, rules=rules)
    offline = tuple(r for r in rules if not is_deployable(r))
    if cfg.eval.trigger != CONTROLLED:  # every rule under that trigger, by default beside the controlled rows
        other = tuple(rule_label(r, cfg.eval.trigger) for r in rules)
        rules = (*rules, *other) if cfg.controlled_rows else other
        offline = offline if cfg.controlled_rows else ()
    return RunContext(
        cfg=cfg,
        spec=spec,
        suites=suites,
        labels={s: spec.label(s) for s in suites},
        insts={s: balanced(load_instances(s, cfg.split), n) for s in suites},
        rules=rules,
        offline=offline,
        eval=ecfg,
        selectors=selectors,
        done=finished(load_done(cfg.out / ROWS, row_key)),
        notes=notes,
        _policies=policies,
    )


def with_selectors(
    cfg: LeaderboardConfig, policy_of: Callable[[str], Any], suites: list[str], rules: tuple[str, ...]
) -> tuple[tuple[str, ...], list[str], dict[str, dict[str, Path]]]:
    """The rules that run, the notes on those left out, and each learned rule's selector per suite.

    The ``b2ff`` rules need a selector made for this policy on every suite: found here, before any episode.
    Asked for by name, a missing one is an error; in the default rule set it is left out with a note (a
    third-party policy still gets its board). An actions-only policy runs what needs no foresight."""
    notes: list[str] = []
    if not is_foresight(policy_of(suites[0])):  # actions-only: no bank, so no-fix (and what needs no foresight)
        if cfg.eval.rules:
            check_actions_only(policy_of(suites[0]), list(rules))
        keep = tuple(r for r in rules if not needs_foresight(r))
        note = f"{cfg.policy} is an actions-only policy (no bank): it runs {', '.join(keep)} only"
        print(note)
        return keep, [note], {}
    spec = PolicySpec.parse(cfg.policy)
    found: dict[str, dict[str, Path]] = {}
    for rule in LEARNED:
        if rule not in rules:
            continue
        why, dirs = [], {}
        for s in suites:
            try:
                dirs[s] = find_selector(policy_of(s), s, selector_path(cfg.eval.selector, rule), rule, spec.label(s))
            except ValueError as err:
                why.append(str(err))
        if not why:
            found[rule] = dirs
            continue
        if cfg.eval.rules:
            raise ValueError("; ".join(why))
        note = f"rule {rule!r} left out: {why[0]}" + (f" (and {len(why) - 1} more suites)" if len(why) > 1 else "")
        print(note)
        notes.append(note)
        rules = tuple(r for r in rules if r != rule)
    return rules, notes, found
