"""Failure types, magnitude bins and the parsing/sampling of failure specs (paper App. E).

Pure numpy; the physical application lives in :mod:`b2ff_gym.inject`.

Units: ``magnitude_m`` in metres for the two XY types, ``angle_deg`` in degrees for laydown.
Bins are 0-based indices into :data:`FAILURE_BINS` (table "Failure-injection magnitude ranges").
"""

from __future__ import annotations

import difflib
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

FAILURE_TYPES: tuple[str, ...] = ("gripper_xy", "object_xy", "object_laydown")

# Paper App. E, table "Failure-injection magnitude ranges".
FAILURE_BINS: dict[str, tuple[tuple[float, float], ...]] = {
    "gripper_xy": ((0.04, 0.06), (0.06, 0.08), (0.08, 0.10)),  # metres
    "object_xy": ((0.01, 0.02), (0.03, 0.04), (0.05, 0.06)),  # metres
    "object_laydown": ((70.0, 85.0), (85.0, 100.0)),  # degrees of tilt about world X or Y
}
# Sampled magnitudes stay this far inside the bin so the *applied* value (measured after the push /
# settling) lands inside it; a requested value may be anywhere in the bin.
SAMPLE_MARGIN: dict[str, float] = {"gripper_xy": 0.002, "object_xy": 0.001, "object_laydown": 1.0}
LAYDOWN_AXES: tuple[str, ...] = ("x", "y")
OBJECT_TYPES = ("object_xy", "object_laydown")

FAILURE_KEYS = ("type", "bin", "magnitude_m", "angle_deg", "direction_deg", "axis", "sign", "step", "object")


def _closest(value: Any, allowed: tuple[str, ...]) -> str:
    match = difflib.get_close_matches(str(value), allowed, n=1)
    return f" (did you mean {match[0]!r}?)" if match else ""


@dataclass(frozen=True)
class FailureSpec:
    """A fully specified failure: everything needed to reproduce one injection."""

    type: str
    bin: int
    step: int  # policy sim step (after the settle steps) at whose end the failure is applied
    magnitude_m: float | None = None  # gripper_xy / object_xy
    direction_deg: float | None = None  # gripper_xy / object_xy: push direction in the world XY plane
    angle_deg: float | None = None  # object_laydown: tilt from the current pose
    axis: str | None = None  # object_laydown: world axis of the tilt, "x" or "y"
    sign: int | None = None  # object_laydown: +1 / -1 rotation sense
    object: str | None = None  # object types: None = the task's goal object not yet in its goal state

    def to_dict(self) -> dict[str, Any]:
        return {k: v for k, v in asdict(self).items() if v is not None}


def _check_number(name: str, value: Any, lo: float, hi: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"failure {name} {value!r} is not a number")
    if not (lo <= float(value) <= hi):
        raise ValueError(f"failure {name} {value!r} is outside the allowed range [{lo}, {hi}]")
    return float(value)


def parse_failure(
    options: dict[str, Any],
    rng: np.random.Generator,
    *,
    step_range: tuple[int, int],
    max_step: int,
    types: tuple[str, ...] = FAILURE_TYPES,
    bins: dict[str, tuple[int, ...]] | None = None,
) -> FailureSpec:
    """Validate a (partial) failure dict and draw every omitted field from ``rng``.

    Draw order is fixed (type, bin, magnitude, direction/axis/sign, step) so the same seed gives the
    same spec whatever was given. ``types``/``bins`` restrict what is *sampled*; an explicitly
    requested value only has to exist.
    """
    if not isinstance(options, dict):
        raise ValueError(f"failure must be a dict or None, got {type(options).__name__}")
    unknown = sorted(set(options) - set(FAILURE_KEYS))
    if unknown:
        raise ValueError(f"unknown failure key(s) {unknown}; allowed: {', '.join(FAILURE_KEYS)}")

    # Always consume the same draws, in the same order.
    u_type, u_bin, u_mag, u_dir, u_axis, u_sign, u_step = rng.random(7)

    ftype = options.get("type")
    if ftype is None:
        ftype = types[int(u_type * len(types))]
    elif ftype not in FAILURE_TYPES:
        raise ValueError(
            f"failure type {ftype!r} is not one of {', '.join(FAILURE_TYPES)}{_closest(ftype, FAILURE_TYPES)}"
        )

    n_bins = len(FAILURE_BINS[ftype])
    fbin = options.get("bin")
    size_key = "angle_deg" if ftype == "object_laydown" else "magnitude_m"
    if fbin is None and options.get(size_key) is not None:  # a magnitude without a bin: the bin it falls in
        fbin = _bin_of(ftype, size_key, options[size_key])
    if fbin is None:
        allowed_bins = (bins or {}).get(ftype, tuple(range(n_bins)))
        fbin = allowed_bins[int(u_bin * len(allowed_bins))]
    elif isinstance(fbin, bool) or not isinstance(fbin, (int, np.integer)) or not 0 <= fbin < n_bins:
        raise ValueError(f"failure bin {fbin!r} for {ftype} is not one of {list(range(n_bins))} {FAILURE_BINS[ftype]}")
    fbin = int(fbin)
    lo, hi = FAILURE_BINS[ftype][fbin]
    margin = SAMPLE_MARGIN[ftype]
    drawn = lo + margin + u_mag * (hi - lo - 2 * margin)

    step = options.get("step")
    if step is None:
        step = int(step_range[0] + u_step * (step_range[1] - step_range[0] + 1))
    elif isinstance(step, bool) or not isinstance(step, (int, np.integer)) or not 1 <= step < max_step:
        raise ValueError(f"failure step {step!r} is not an integer in 1..{max_step - 1}")

    obj = options.get("object")
    if obj is not None and ftype == "gripper_xy":
        raise ValueError("failure key 'object' only applies to object_xy / object_laydown")

    xy_keys, lay_keys = {"magnitude_m", "direction_deg"}, {"angle_deg", "axis", "sign"}
    wrong = sorted((lay_keys if ftype != "object_laydown" else xy_keys) & set(options))
    if wrong:
        raise ValueError(f"failure key(s) {wrong} do not apply to type {ftype}")

    if ftype == "object_laydown":
        angle = options.get("angle_deg")
        angle = drawn if angle is None else _check_number("angle_deg", angle, lo, hi)
        axis = options.get("axis")
        if axis is None:
            axis = LAYDOWN_AXES[int(u_axis * 2)]
        elif axis not in LAYDOWN_AXES:
            raise ValueError(f"failure axis {axis!r} is not one of {', '.join(LAYDOWN_AXES)}")
        sign = options.get("sign")
        if sign is None:
            sign = 1 if u_sign < 0.5 else -1
        elif sign not in (1, -1):
            raise ValueError(f"failure sign {sign!r} is not one of 1, -1")
        return FailureSpec(ftype, fbin, int(step), angle_deg=angle, axis=axis, sign=int(sign), object=obj)

    mag = options.get("magnitude_m")
    mag = drawn if mag is None else _check_number("magnitude_m", mag, lo, hi)
    direction = options.get("direction_deg")
    direction = 360.0 * u_dir if direction is None else _check_number("direction_deg", direction, 0.0, 360.0)
    return FailureSpec(ftype, fbin, int(step), magnitude_m=mag, direction_deg=direction, object=obj)


def _bin_of(ftype: str, key: str, value: Any) -> int:
    """The first bin of ``ftype`` whose range holds ``value`` (a clear error when none does)."""
    v = _check_number(key, value, -np.inf, np.inf)
    for k, (lo, hi) in enumerate(FAILURE_BINS[ftype]):
        if lo <= v <= hi:
            return k
    ranges = ", ".join(f"{k}: [{lo:g}, {hi:g}]" for k, (lo, hi) in enumerate(FAILURE_BINS[ftype]))
    raise ValueError(f"failure {key} {value!r} is in none of the {ftype} bins ({ranges})")


def in_bin(ftype: str, fbin: int, value: float) -> bool:
    lo, hi = FAILURE_BINS[ftype][fbin]
    return lo <= value <= hi
