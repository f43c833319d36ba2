"""Recovery-time selection rules (paper App. F, "Summary of recovery-time selection rules").

Every rule sees the same recovery context (o_f, H_f, C_f, encodings) and decides the visual
condition of the W recovery chunks; they differ only in that condition. Rules are registered objects,
created by name (``make_rule("fixed-current")``); an unknown name raises with the closest match. The
candidate oracle is registered too (``oracle``): an upper bound that declares it needs the env's
snapshot (``needs_snapshot``), so only the evaluation harness runs it.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from b2ff_policy.protocol import JittersMilestones, Milestone, Observation
from b2ff_policy.registry import bind, create, factory_options
from b2ff_policy.selection import RecoveryContext, Selection, SelectionRule
from b2ff_policy.selector.rule import B2FFAbstain, B2FFSelector

__all__ = ["RecoveryContext", "Selection", "SelectionRule"]  # the rule protocol, defined below the rules


class _Rule:
    name = ""
    uses_bank = True
    needs_foresight = True  # needs act / imagine / encode (False: an actions-only policy runs it)
    needs_snapshot = False  # True: evaluated offline by the harness from the env's snapshot (not deployable)
    # chunk_milestone returns v* unchanged for all W chunks: two such rules choosing the same candidate
    # produce the same episode (the harness reuses the candidate's branch, as the oracle runs it)
    holds_selection = True

    def select(self, ctx: RecoveryContext) -> Selection:  # pragma: no cover - interface
        raise NotImplementedError

    def chunk_milestone(self, sel: Selection, k: int, obs: Observation, ctx: RecoveryContext) -> Milestone:
        assert sel.milestone is not None
        return sel.milestone  # held fixed for all W chunks (Algorithm 1)


def _by_offset(ctx: RecoveryContext, want: int) -> Selection:
    """The candidate with offset ``want``; if that index fell outside the bank (only possible below 1),
    the valid candidate whose offset is nearest (ties: the later one)."""
    if not ctx.candidates:
        raise ValueError(f"empty candidate set at f={ctx.f}")
    best = min(
        range(len(ctx.candidates)), key=lambda i: (abs(ctx.candidates[i].offset - want), -ctx.candidates[i].offset)
    )
    return Selection(ctx.candidates[best].milestone, best)


class NoFix(_Rule):
    """UD-VLA baseline: nominal execution, no explicit recovery."""

    name, uses_bank, needs_foresight = "no-fix", False, False

    def select(self, ctx: RecoveryContext) -> Selection:
        return Selection(None)


class FailedStateReplan(_Rule):
    """One future re-predicted from the failed observation o_f, held for the window."""

    name, uses_bank = "replan", False

    def select(self, ctx: RecoveryContext) -> Selection:
        v, _ = ctx.policy.predict(ctx.obs)
        return Selection(v)


class FixedOffset(_Rule):
    def __init__(self, name: str, offset: int) -> None:
        self.name, self.offset = name, offset

    def select(self, ctx: RecoveryContext) -> Selection:
        return _by_offset(ctx, self.offset)


class RandomCandidate(_Rule):
    """A uniformly sampled valid candidate (seeded per episode)."""

    name = "random"

    def select(self, ctx: RecoveryContext) -> Selection:
        i = int(ctx.rng.integers(len(ctx.candidates)))
        return Selection(ctx.candidates[i].milestone, i)


class VisualNearest(_Rule):
    """The candidate most similar to o_f (cosine in the policy's frozen feature space)."""

    name = "visual-nearest"

    def select(self, ctx: RecoveryContext) -> Selection:
        z = ctx.policy.encode(ctx.obs)
        c = ctx.encodings()
        cos = c @ z / (np.linalg.norm(c, axis=1) * np.linalg.norm(z) + 1e-12)
        i = int(np.argmax(cos))
        return Selection(ctx.candidates[i].milestone, i, [float(s) for s in cos])


class JitteredNominal(_Rule):
    """Control the paper lacks: each recovery chunk's subgoal is re-predicted from the current observation
    and perturbed with seeded noise. A policy says how its milestones are jittered
    (``protocol.JittersMilestones``); by default Gaussian noise of std ``sigma`` times the payload's own
    scale (its distance to the observation's milestone) on the whole float payload. Any gain from
    milestone *selection* must beat this."""

    name, uses_bank, holds_selection = "jittered-nominal", False, False

    def __init__(self, sigma: float = 0.1) -> None:
        self.sigma = sigma

    def select(self, ctx: RecoveryContext) -> Selection:
        v, _ = ctx.policy.predict(ctx.obs)
        p = v.payload
        if not isinstance(ctx.policy, JittersMilestones) and (isinstance(p, dict) or np.asarray(p).dtype.kind != "f"):
            raise ValueError(
                "jittered-nominal needs a float array payload, or a policy with jitter_milestone() "
                f"(protocol.JittersMilestones); {type(ctx.policy).__name__} has neither"
            )
        return Selection(v)

    def chunk_milestone(self, sel: Selection, k: int, obs: Observation, ctx: RecoveryContext) -> Milestone:
        v, _ = ctx.policy.predict(obs)
        ref = ctx.policy.milestone_from_obs(obs)
        if isinstance(ctx.policy, JittersMilestones):
            return ctx.policy.jitter_milestone(v, ctx.rng, self.sigma, ref)
        return gaussian_jitter(v, ctx.rng, self.sigma, ref)


def gaussian_jitter(v: Milestone, rng: np.random.Generator, sigma: float, reference: Milestone) -> Milestone:
    """The default jitter: N(0, sigma) times |payload - reference| + 1e-3, on the whole float payload."""
    p = np.asarray(v.payload)
    scale = np.abs(p - np.asarray(reference.payload)) + 1e-3
    noisy = p + rng.normal(0.0, sigma, p.shape) * scale
    return Milestone(payload=noisy.astype(p.dtype))


class ChosenCandidate(_Rule):
    """Candidate number ``i`` of C_f (the last one if C_f is shorter): the oracle's per-candidate branch."""

    def __init__(self, i: int) -> None:
        self.i = i
        self.name = f"candidate-{i}"

    def select(self, ctx: RecoveryContext) -> Selection:
        i = min(self.i, len(ctx.candidates) - 1)
        return Selection(ctx.candidates[i].milestone, i)


class CandidateOracle(_Rule):
    """Candidate oracle (App. F, upper bound): every candidate of C_f held for the W action-only chunks,
    then nominal to the end; succeeds if any candidate does. Its per-candidate outcomes are the
    counterfactual labels of the learned selector (App. D.3).

    It needs the env's snapshot at the failure (``needs_snapshot``): the evaluation harness runs one
    ``branches`` rule per candidate from that state and combines them with ``outcome``. It cannot run
    online in a ``RecoveryWrapper``."""

    name = "oracle"
    needs_snapshot = True

    def select(self, ctx: RecoveryContext) -> Selection:
        raise RuntimeError(
            "the candidate oracle cannot select online: it runs every candidate from the env's snapshot "
            "(b2ff_policy.harness.run_instance)"
        )

    @staticmethod
    def branches(n_candidates: int) -> list[ChosenCandidate]:
        """One rule per candidate of C_f, in C_f order."""
        return [ChosenCandidate(i) for i in range(n_candidates)]

    @staticmethod
    def outcome(labels: list[bool]) -> tuple[bool, int]:
        """(success, the candidate whose episode the row reports): any success, the first successful one."""
        return any(labels), (labels.index(True) if any(labels) else 0)


RULES: dict[str, Any] = {
    "no-fix": NoFix,
    "replan": FailedStateReplan,
    "fixed-previous": lambda: FixedOffset("fixed-previous", -1),
    "fixed-current": lambda: FixedOffset("fixed-current", 0),
    "fixed-near": lambda: FixedOffset("fixed-near", +1),
    "random": RandomCandidate,
    "visual-nearest": VisualNearest,
    "jittered-nominal": JitteredNominal,
    "b2ff": B2FFSelector,  # the learned selector (Sec. 3.3); bound to a trained selector for the policy
    "b2ff-abstain": B2FFAbstain,  # the same over C_f + {no-fix} (issue 26): may keep the nominal policy
    "oracle": CandidateOracle,  # upper bound, not deployable: last, so tables list it after the rules
}


def rule_options(name: str, **available: Any) -> dict[str, Any]:
    """The run options (e.g. ``selector``) that rule ``name``'s factory takes, among ``available``
    (None values left out): the harness passes each rule only what it declares."""
    return factory_options(RULES, name, **available)


def is_deployable(name: str) -> bool:
    """Whether rule ``name`` can run online (the oracle cannot: it needs the env's snapshot)."""
    return not getattr(make_rule(name), "needs_snapshot", False)


def deployable_rules() -> tuple[str, ...]:
    """The registered rules that run online, in registration order."""
    return tuple(n for n in RULES if is_deployable(n))


def make_rule(name: str, *, policy: Any = None, suite: str | None = None, **kwargs: Any) -> SelectionRule:
    """A registered rule by name (``RULES``); unknown names raise with the closest match. A rule that
    needs the run's policy or suite (``registry.Binds``) is bound to them here."""
    return bind(create("selection rule", RULES, name, **kwargs), policy, suite)
