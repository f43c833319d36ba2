"""The scripted expert's skill interface: one skill per sub-goal of the task's BDDL goal."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from b2ff_gym.expert.planner import ScriptedExpert


class Skill:
    """One sub-goal; ``act`` returns a 7-D action, or None once the skill is finished."""

    name = "skill"

    def __init__(self, expert: ScriptedExpert, goal: list[str]) -> None:
        self.x = expert
        self.s = expert.scene
        self.cfg = expert.cfg
        self.goal = goal
        self.phase = "start"
        self.retries = 0

    def act(self) -> NDArray[np.float64] | None:  # pragma: no cover - interface
        raise NotImplementedError
