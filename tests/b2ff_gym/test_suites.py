"""Suite names: ours or LIBERO's, in any case; an unknown one names the allowed ones."""

from __future__ import annotations

import pytest

from b2ff_gym import load_instances
from b2ff_gym.suites import get_suite


@pytest.mark.parametrize("name", ["Goal", "goal", "GOAL", "libero_goal", "LIBERO_GOAL"])
def test_suite_names_are_case_insensitive(name):
    assert get_suite(name).name == "Goal"


def test_instances_by_any_spelling_are_the_same_file():
    assert load_instances("object", "test") == load_instances("Object", "test")


def test_an_unknown_suite_names_the_allowed_ones():
    with pytest.raises(ValueError, match="is not one of Object \\(libero_object\\)"):
        get_suite("objects")
