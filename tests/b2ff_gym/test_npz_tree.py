"""``b2ff_gym.npz_tree``: nested state round-trips bit for bit through one npz, with no pickle."""

from __future__ import annotations

import dataclasses
import zipfile
from collections import OrderedDict

import numpy as np
import pytest

from b2ff_gym import npz_tree


@dataclasses.dataclass(frozen=True)
class _Point:
    xy: np.ndarray
    name: str = "p"


class _Plain:
    def __init__(self, v):
        self.v = v


npz_tree.register(_Point)
npz_tree.register(_Plain)


def _same(a, b) -> bool:
    if isinstance(a, np.ndarray) or isinstance(a, np.generic):
        return type(a) is type(b) and a.dtype == b.dtype and np.asarray(a).tobytes() == np.asarray(b).tobytes()
    if isinstance(a, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, dict):
        return type(a) is type(b) and list(a) == list(b) and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, _Point):
        return isinstance(b, _Point) and _same(a.xy, b.xy) and a.name == b.name
    if isinstance(a, _Plain):
        return isinstance(b, _Plain) and _same(a.v, b.v)
    if isinstance(a, float):
        return np.float64(a).tobytes() == np.float64(b).tobytes()
    return type(a) is type(b) and a == b


def test_round_trip_bit_for_bit(tmp_path):
    tree = {
        "floats": [0.1, -0.0, 1e-310, float("inf"), 2.0 / 3.0],
        "ints": (1, -(2**70), True, None),
        "arrays": {"f32": np.arange(6, dtype=np.float32).reshape(2, 3), "u8": np.zeros((2, 2, 3), np.uint8)},
        "scalars": [np.float64(0.3), np.int64(7), np.bool_(True)],
        "keys": {1: "int key", "__x": "a reserved-looking key", (2, 3): "tuple key"},
        "ordered": OrderedDict([("b", 1), ("a", 2)]),
        "objects": [_Point(np.array([1.5, 2.5])), _Plain({"w": np.ones(3)})],
        "rng": np.random.default_rng(5).bit_generator.state,
    }
    back = npz_tree.load(npz_tree.save(tmp_path / "t.npz", tree))
    assert _same(tree, back)
    rng = np.random.default_rng()
    rng.bit_generator.state = back["rng"]
    assert rng.random() == np.random.default_rng(5).random()
    with zipfile.ZipFile(tmp_path / "t.npz") as z:  # arrays and one JSON document, nothing else
        assert all(n.endswith(".npy") for n in z.namelist())
    assert not list(tmp_path.glob("*.tmp"))


def test_what_cannot_be_stored_without_pickle_is_refused(tmp_path):
    class Unregistered:
        pass

    with pytest.raises(TypeError, match="Unregistered is not registered"):
        npz_tree.save(tmp_path / "x.npz", {"a": Unregistered()})
    with pytest.raises(TypeError, match="object array"):
        npz_tree.save(tmp_path / "x.npz", np.array([{}], dtype=object))
    assert not list(tmp_path.iterdir())  # no half-written file
    doc = '{"__type__": "os:system", "state": "echo hi"}'
    np.savez(tmp_path / "evil.npz", __tree__=np.array(doc))
    with pytest.raises(ValueError, match="'os:system' is not registered"):
        npz_tree.load(tmp_path / "evil.npz")
