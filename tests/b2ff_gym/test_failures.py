"""Failure-spec parsing and sampling (pure numpy, no MuJoCo)."""

from __future__ import annotations

import numpy as np
import pytest

from b2ff_gym.failures import FAILURE_BINS, FAILURE_TYPES, SAMPLE_MARGIN, parse_failure


def _parse(opts, seed=0, **kw):
    kw.setdefault("step_range", (30, 100))
    kw.setdefault("max_step", 300)
    return parse_failure(opts, np.random.default_rng(seed), **kw)


def test_same_rng_same_spec_and_every_field_drawn():
    a, b = _parse({}, seed=3), _parse({}, seed=3)
    assert a == b
    specs = [_parse({}, seed=s) for s in range(300)]
    assert {s.type for s in specs} == set(FAILURE_TYPES)
    for s in specs:
        lo, hi = FAILURE_BINS[s.type][s.bin]
        value = s.angle_deg if s.type == "object_laydown" else s.magnitude_m
        m = SAMPLE_MARGIN[s.type]
        assert lo + m <= value <= hi - m
        assert 30 <= s.step <= 100


def test_given_fields_are_kept_and_draw_order_is_fixed():
    s = _parse({"type": "object_xy", "bin": 2, "direction_deg": 40, "step": 90}, seed=1)
    assert (s.type, s.bin, s.direction_deg, s.step) == ("object_xy", 2, 40.0, 90)
    # giving the type does not shift the other draws
    free = _parse({}, seed=5)
    fixed = _parse({"type": free.type}, seed=5)
    assert free == fixed


def test_restricting_types_and_bins():
    specs = [_parse({}, seed=s, types=("object_laydown",), bins={"object_laydown": (1,)}) for s in range(50)]
    assert {(s.type, s.bin) for s in specs} == {("object_laydown", 1)}
    assert {s.axis for s in specs} == {"x", "y"} and {s.sign for s in specs} == {1, -1}


@pytest.mark.parametrize(
    ("opts", "match"),
    [
        ("object_xy", "must be a dict"),
        ({"type": "object_laydown", "axis": "z"}, "x, y"),
        ({"type": "object_laydown", "sign": 2}, "1, -1"),
        ({"type": "gripper_xy", "direction_deg": 400}, r"\[0.0, 360.0\]"),
        ({"type": "gripper_xy", "bin": True}, "not one of"),
        ({"type": "gripper_xy", "step": 300}, "1..299"),
    ],
)
def test_bad_specs_raise(opts, match):
    with pytest.raises(ValueError, match=match):
        _parse(opts)


def test_a_magnitude_without_a_bin_is_checked_against_the_bin_it_falls_in():
    """Issue 40: {"type": "object_laydown", "angle_deg": 80} is bin 0 on every seed (it failed on 2 of seeds 0-5
    with "outside [85, 100]" when the bin was drawn from the seed)."""
    for seed in range(6):
        s = _parse({"type": "object_laydown", "angle_deg": 80}, seed=seed)
        assert (s.bin, s.angle_deg) == (0, 80.0)
        g = _parse({"type": "gripper_xy", "magnitude_m": 0.09}, seed=seed)
        assert (g.bin, g.magnitude_m) == (2, 0.09)
    # the other draws do not move: the spec equals the one with the bin given
    assert _parse({"type": "object_xy", "magnitude_m": 0.035}, seed=4) == _parse(
        {"type": "object_xy", "bin": 1, "magnitude_m": 0.035}, seed=4
    )
    with pytest.raises(ValueError, match=r"in none of the object_xy bins \(0: \[0.01, 0.02\]"):
        _parse({"type": "object_xy", "magnitude_m": 0.025})
    with pytest.raises(ValueError, match=r"outside the allowed range \[85.0, 100.0\]"):
        _parse({"type": "object_laydown", "bin": 1, "angle_deg": 80})  # a given bin still binds
