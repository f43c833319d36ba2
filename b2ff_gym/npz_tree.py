"""Nested Python state as one ``.npz`` file, without pickle: for caches that must restore bit for bit.

A *tree* is dicts, lists, tuples, NumPy arrays and scalars, Python scalars, strings, None, and objects of
the registered types (``register``: a name, how to take the object apart into a tree and how to put it
back). Arrays (NumPy scalars as 0-d arrays, so their dtype survives) are stored as the archive's members;
everything else is one JSON document in the member ``__tree__``, whose floats round-trip exactly (Python
writes the shortest repr that reads back the same double). ``np.load(..., allow_pickle=False)`` reads it,
and decoding builds only registered types: a file cannot make the reader run code. The file is written to
a temporary name and renamed, so a reader never sees half a file.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import os
import tempfile
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

_TYPES: dict[str, tuple[type, Callable[[Any], Any], Callable[[Any], Any]]] = {}
_NAMES: dict[type, str] = {}
_BY_NAME: set[str] = set()  # "module:qualname" of classes registered on first use (register_by_name)


def register(cls: type, name: str | None = None, *, get: Callable | None = None, make: Callable | None = None) -> None:
    """Let trees hold ``cls``: ``get(obj)`` gives its state as a tree, ``make(state)`` rebuilds it. Defaults:
    a dataclass by its fields (rebuilt through its constructor), any other class by its ``__dict__``
    (rebuilt without calling ``__init__``)."""
    name = name or f"{cls.__module__}:{cls.__qualname__}"
    if dataclasses.is_dataclass(cls):
        get = get or (lambda o: {f.name: getattr(o, f.name) for f in dataclasses.fields(o)})
        make = make or (lambda d: cls(**d))
    else:
        get = get or (lambda o: dict(vars(o)))

        def _make(d: dict[str, Any]) -> Any:
            obj = cls.__new__(cls)
            obj.__dict__.update(d)
            return obj

        make = make or _make
    _TYPES[name] = (cls, get, make)
    _NAMES[cls] = name


def register_by_name(name: str) -> None:
    """Register the class ``"module:qualname"`` (default state) when a tree first holds one, so that
    naming a heavy library's class does not import it."""
    _BY_NAME.add(name)


def _lazy(cls: type) -> str | None:
    name = f"{cls.__module__}:{cls.__qualname__}"
    if name in _BY_NAME:
        register(cls, name)
        return name
    return None


def _encode(x: Any, arrays: dict[str, np.ndarray]) -> Any:
    if isinstance(x, np.ndarray) or isinstance(x, np.generic):
        if isinstance(x, np.ndarray) and x.dtype == object:
            raise TypeError("an object array cannot be stored without pickle")
        key = f"a{len(arrays)}"
        arrays[key] = np.asarray(x)
        return {"__nd__": key, "scalar": isinstance(x, np.generic)}
    if x is None or isinstance(x, (bool, int, float, str)):
        if type(x) not in (type(None), bool, int, float, str):  # e.g. an IntEnum: not a plain value
            raise TypeError(f"{type(x).__name__} is not registered for npz_tree")
        return x
    if isinstance(x, list):
        return [_encode(v, arrays) for v in x]
    if isinstance(x, tuple) and type(x) is tuple:
        return {"__tuple__": [_encode(v, arrays) for v in x]}
    if isinstance(x, dict) and type(x) is dict:
        if all(type(k) is str and not k.startswith("__") for k in x):
            return {k: _encode(v, arrays) for k, v in x.items()}
        return {"__items__": [[_encode(k, arrays), _encode(v, arrays)] for k, v in x.items()]}
    name = _NAMES.get(type(x)) or _lazy(type(x))
    if name is None:
        raise TypeError(f"{type(x).__module__}.{type(x).__qualname__} is not registered for npz_tree")
    return {"__type__": name, "state": _encode(_TYPES[name][1](x), arrays)}


def _decode(x: Any, arrays: Any) -> Any:
    if isinstance(x, list):
        return [_decode(v, arrays) for v in x]
    if not isinstance(x, dict):
        return x
    if "__nd__" in x:
        a = arrays[x["__nd__"]]
        return a[()] if x["scalar"] else a
    if "__tuple__" in x:
        return tuple(_decode(v, arrays) for v in x["__tuple__"])
    if "__items__" in x:
        return {_decode(k, arrays): _decode(v, arrays) for k, v in x["__items__"]}
    if "__type__" in x:
        if x["__type__"] not in _TYPES and x["__type__"] in _BY_NAME:
            module, _, qualname = x["__type__"].partition(":")
            _lazy(getattr(importlib.import_module(module), qualname))
        if x["__type__"] not in _TYPES:
            raise ValueError(f"npz_tree type {x['__type__']!r} is not registered here")
        return _TYPES[x["__type__"]][2](_decode(x["state"], arrays))
    return {k: _decode(v, arrays) for k, v in x.items()}


def save(path: str | Path, tree: Any) -> Path:
    """Write ``tree`` to ``path`` (compressed npz; atomically: a temporary file renamed)."""
    path = Path(path)
    arrays: dict[str, np.ndarray] = {}
    doc = json.dumps(_encode(tree, arrays), allow_nan=True)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez_compressed(f, __tree__=np.array(doc), **arrays)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def load(path: str | Path) -> Any:
    """The tree ``save`` wrote (arrays are read into memory; no pickle)."""
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    return _decode(json.loads(str(arrays.pop("__tree__"))), arrays)


register(OrderedDict, "OrderedDict", get=lambda o: list(o.items()), make=OrderedDict)
