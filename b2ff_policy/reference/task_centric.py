"""Task-centric action features (issue 39, lever 1: "object-centric milestone features").

The shipped action head reads every feature of (x, v - x), world-frame positions included, so a held
milestone pulls the arm toward the nominal plan's absolute eef pose and toward where *every* object used
to be relative to the gripper. After an object is shifted or laid down that is no longer where the task
is. ``b2ff train-policy --action-features task`` masks the action head to the task's own objects:

    kept     eef rotation and gripper; the target object's and the goal object's (object - eef) offsets
             and rotations (their difference is the target's place relative to its goal); articulation joints
    dropped  every world-frame position (eef and objects) and every other object

per task, from its first goal predicate (``task_slots``: ``in alphabet_soup_1 basket_1_contain_region``
-> target ``alphabet_soup_1``, goal ``basket_1``). A held milestone then says "the gripper where it should
be relative to the object, the object where it should be relative to its goal", which stays right after
the object moves. A task whose target is a fixture (a drawer, a stove) reads as ``relative``.

Only the action head changes: the foresight, the milestones, ``encode`` and the bank are the reference
policy's. Its own module (the reference policy's ``model.py`` / ``features.py`` are part of every shipped
checkpoint's fingerprint, which an edit there would change).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from b2ff_policy.reference.features import ROBOT_DIM, SLOT_DIM, action_feature_mask
from b2ff_policy.reference.model import ForesightNet, ModelConfig
from b2ff_policy.reference.policy import ReferencePolicy

TASK = "task"  # the action_features value of this module's networks


def task_slots(objects: list[str], goal_state: list[list[str]]) -> tuple[int, int]:
    """(target, goal) object slots of a task from its first goal predicate (``suites.task_meta``): the
    predicate's object, and the object owning the goal region (``basket_1`` for ``basket_1_contain_region``);
    -1 where it is a fixture or absent."""
    pred = goal_state[0] if goal_state else []
    target = objects.index(pred[1]) if len(pred) > 1 and pred[1] in objects else -1
    goal = -1
    if len(pred) > 2:
        owners = [k for k, name in enumerate(objects) if pred[2] == name or pred[2].startswith(name + "_")]
        goal = owners[0] if owners else -1
    return target, goal


def suite_task_slots(suite: str, n_tasks: int) -> tuple[tuple[int, int], ...]:
    """Every task's ``task_slots`` in a suite."""
    from b2ff_gym.suites import task_meta

    return tuple(task_slots(task_meta(suite, t)["objects"], task_meta(suite, t)["goal_state"]) for t in range(n_tasks))


def task_mask(dim: int, n_slots: int, slots: tuple[int, int]) -> NDArray[np.float32]:
    """(dim,) 0/1 mask of what the task-centric action head reads for one task's (target, goal) slots."""
    target, goal = slots
    if target < 0:
        return action_feature_mask(dim, n_slots, "relative")
    m = np.zeros(dim, np.float32)
    m[3:ROBOT_DIM] = 1  # eef rotation, gripper
    for k in (target, goal):
        if 0 <= k < n_slots:
            b = ROBOT_DIM + SLOT_DIM * k
            m[b + 3 : b + SLOT_DIM] = 1  # object - eef, rotation
    m[ROBOT_DIM + SLOT_DIM * n_slots :] = 1  # articulation joints
    return m


@dataclasses.dataclass(frozen=True)
class TaskModelConfig(ModelConfig):
    """``ModelConfig`` with each task's (target, goal) slots; ``action_features`` is ``"task"``."""

    task_slots: tuple[tuple[int, int], ...] = ()


class TaskCentricNet(ForesightNet):
    """A ``ForesightNet`` whose action head reads ``task_mask`` of the episode's task."""

    def __init__(self, cfg: TaskModelConfig) -> None:
        if cfg.action_features != TASK:
            raise ValueError(f"TaskCentricNet needs action_features={TASK!r}, got {cfg.action_features!r}")
        if len(cfg.task_slots) != cfg.n_tasks:
            raise ValueError(f"{cfg.n_tasks} tasks need {cfg.n_tasks} task_slots, got {len(cfg.task_slots)}")
        super().__init__(dataclasses.replace(cfg, action_features="both"))  # layers and buffers as usual
        self.cfg = cfg
        masks = np.stack([task_mask(cfg.feature_dim, cfg.n_slots, tuple(s)) for s in cfg.task_slots])
        self.amask = torch.from_numpy(masks)  # (n_tasks, F); a non-persistent buffer, as ForesightNet's

    def actions(self, x: torch.Tensor, v: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        m = self.amask[task]
        h = torch.cat([self.norm(x) * m, (v - x) / self.sd * m, self.task(task)], -1)
        return self.action(h).view(-1, self.cfg.chunk_length, 7)


def is_task_centric(meta: dict[str, Any]) -> bool:
    """Whether a checkpoint's config.json describes a task-centric network."""
    return meta.get("model", {}).get("action_features") == TASK


class TaskCentricPolicy(ReferencePolicy):
    """The reference policy with a task-centric action head (``reference,checkpoint=DIR`` loads it when the
    checkpoint says so)."""

    @classmethod
    def load(cls, path: str | Path) -> TaskCentricPolicy:
        from safetensors.torch import load_file

        path = Path(path)
        meta = json.loads((path / "config.json").read_text())
        m = dict(meta["model"])
        m["task_slots"] = tuple(tuple(s) for s in m.get("task_slots", ()))
        cfg = TaskModelConfig(**m)
        if cfg.members != 1:
            raise ValueError(f"{path}: task-centric checkpoints hold one net, not an ensemble of {cfg.members}")
        net = TaskCentricNet(cfg)
        net.load_state_dict(load_file(str(path / "model.safetensors")))
        return cls(net, meta, path)

    def fingerprint(self) -> dict[str, Any]:
        import sys

        from b2ff_policy.policies import source_hash

        fp = super().fingerprint()
        return fp | {"code": fp["code"] + source_hash(sys.modules[__name__])}
