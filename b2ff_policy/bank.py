"""The familiar-future bank and the local candidate set (paper Sec. 3.1, App. A.1).

Before any action is executed, the frozen policy imagines M milestones from the clean first
observation: v_0 = o_0, v_m = imagine(v_{m-1}) for m = 1..M. At recovery index f the candidate set is

    C_f = { v_{f+d} | d in Delta, 1 <= f+d <= |B| }

after a deterministic *tail extension*: if max_d (f+d) exceeds the bank, imagination continues from
the last milestone until that index exists. Indices below 1 are dropped, never extended backward.

With a bank spacing S > 1 (``BankConfig.spacing``, for a policy whose action head aims several chunks
ahead: "goals at several horizons, with the bank's spacing to match") the candidates are S milestones
apart, C_f = { v_{f+S*d} }: d still counts candidates, so every rule and selector keeps its offsets.
"""

from __future__ import annotations

import dataclasses

from b2ff_policy.protocol import ForesightPolicy, Milestone, Observation


@dataclasses.dataclass(frozen=True)
class BankConfig:
    """Bank size and candidate offsets (paper Sec. 4.1 defaults)."""

    size: int = 12  # M_0: milestones imagined before execution
    offsets: tuple[int, ...] = (-1, 0, 1, 2, 4)  # Delta: candidate offsets around the recovery index f
    spacing: int = 1  # S: candidate d is milestone f + S*d (1: the paper's one-chunk milestones)


@dataclasses.dataclass(frozen=True)
class Candidate:
    """One member of C_f: its offset d, bank index f + d (1-based) and milestone."""

    offset: int
    index: int
    milestone: Milestone


class FamiliarFutureBank:
    """B = [v_1, ..., v_M] (1-based, as in the paper), grown only at its tail."""

    def __init__(self, policy: ForesightPolicy, origin: Milestone, milestones: list[Milestone]) -> None:
        self.policy = policy
        self.origin = origin  # v_0 = o_0
        self.milestones = list(milestones)
        self.initial_size = len(milestones)
        self.extended = 0  # milestones added by tail extension

    @classmethod
    def build(cls, policy: ForesightPolicy, obs0: Observation, size: int) -> FamiliarFutureBank:
        """BuildBank (Algorithm 1): M recursive ``imagine`` calls from o_0; no action is executed."""
        if size < 1:
            raise ValueError(f"bank size must be >= 1, got {size}")
        v = policy.milestone_from_obs(obs0)
        origin, out = v, []
        for m in range(1, size + 1):
            v = _indexed(policy.imagine(v), m)
            out.append(v)
        return cls(policy, origin, out)

    def __len__(self) -> int:
        return len(self.milestones)

    def __getitem__(self, m: int) -> Milestone:
        """v_m for 1 <= m <= |B|."""
        if not 1 <= m <= len(self.milestones):
            raise IndexError(f"bank index {m} outside 1..{len(self.milestones)}")
        return self.milestones[m - 1]

    def extend_to(self, m: int) -> None:
        """Tail extension: imagine from the last milestone until index ``m`` exists."""
        while len(self.milestones) < m:
            nxt = len(self.milestones) + 1
            self.milestones.append(_indexed(self.policy.imagine(self.milestones[-1]), nxt))
            self.extended += 1

    def candidates(self, f: int, offsets: tuple[int, ...], spacing: int = 1) -> list[Candidate]:
        """BuildCandidates(B, f, Delta): the valid candidates in the order of ``offsets``, candidate d at
        bank index f + spacing*d."""
        if not offsets:
            raise ValueError("candidate offsets are empty")
        if spacing < 1:
            raise ValueError(f"bank spacing must be >= 1, got {spacing}")
        idx = [(d, f + spacing * d) for d in offsets]
        self.extend_to(max(m for _, m in idx))
        return [Candidate(d, m, self[m]) for d, m in idx if 1 <= m <= len(self.milestones)]

    @property
    def nbytes(self) -> int:
        return sum(m.nbytes for m in self.milestones)


def _indexed(m: Milestone, index: int) -> Milestone:
    return m if m.index == index else dataclasses.replace(m, index=index)
