"""The scripted expert's skills, one module per family: pick and place, articulated fixtures, push."""

from b2ff_gym.expert.skills.articulated import Articulated, Door, Drawer, TurnKnob, fixture_joint
from b2ff_gym.expert.skills.base import Skill
from b2ff_gym.expert.skills.pick_place import Insert, PickPlace, Relocate
from b2ff_gym.expert.skills.push import Push

__all__ = [
    "Articulated",
    "Door",
    "Drawer",
    "Insert",
    "PickPlace",
    "Push",
    "Relocate",
    "Skill",
    "TurnKnob",
    "fixture_joint",
]
