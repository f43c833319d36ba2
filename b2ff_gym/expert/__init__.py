"""A privileged, closed-loop scripted expert for every LIBERO task (paper Sec. 4.1: a failure is
recoverable when the task stays feasible; the expert finishing it from the perturbed state checks that).
It composes skills for the BDDL goal into 7-D OSC actions in the env's own convention."""

from b2ff_gym.expert.planner import (
    SKILLS,
    ExpertConfig,
    ScriptedExpert,
    make_skill,
    plan_goals,
    precondition,
    run_expert_episode,
)
from b2ff_gym.expert.scene import Grasp, Scene, enclosed, in_drawer_path, pitched, ray, toward_base, travel_height
from b2ff_gym.expert.skills import (
    Articulated,
    Door,
    Drawer,
    Insert,
    PickPlace,
    Push,
    Relocate,
    Skill,
    TurnKnob,
    fixture_joint,
)

__all__ = [
    "SKILLS",
    "Articulated",
    "Door",
    "Drawer",
    "ExpertConfig",
    "Grasp",
    "Insert",
    "PickPlace",
    "Push",
    "Relocate",
    "Scene",
    "ScriptedExpert",
    "Skill",
    "TurnKnob",
    "enclosed",
    "fixture_joint",
    "in_drawer_path",
    "make_skill",
    "pitched",
    "plan_goals",
    "precondition",
    "ray",
    "run_expert_episode",
    "toward_base",
    "travel_height",
]
