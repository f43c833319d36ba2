"""The wire format of ``b2ff serve`` (protocol ``b2ff-remote/1``; the whole schema: ``SCHEMA.md`` here).

Frames are openpi's: msgpack with numpy arrays as ``__ndarray__`` maps (``openpi_client.msgpack_numpy``,
never pickle), one dict request and one dict response per call, a text frame for an error. This
module turns the protocol's values (observations, milestones, task metadata, rng states) into plain
msgpack values and back, and checks what comes off the wire before any policy sees it.
"""

from __future__ import annotations

import dataclasses
import math
import os
from typing import Any

import msgpack
import numpy as np
from openpi_client import msgpack_numpy

from b2ff_policy.protocol import Milestone, TaskInfo

PROTOCOL = "b2ff-remote/1"
# request modes; a request without "mode" is openpi's plain ``infer`` (answered from ``predict``)
MODES = ("reset", "predict", "act", "imagine", "milestone_from_obs", "encode", "jitter")
MAX_MESSAGE_BYTES = 16 * 2**20  # default frame limit both ways (a 224 px rgb+wrist observation is ~0.3 MiB)
MAX_BATCH = 256  # items of one batched ``encode``
_KINDS = "biuf"  # numeric dtypes a request may carry (bool, int, uint, float); no objects, no void


def api_key_from(env_var: str | None, flag: str = "api_key_env") -> str | None:
    """The API key held by the environment variable ``env_var`` (never the command line); None without one."""
    if env_var is None:
        return None
    key = os.environ.get(env_var)
    if not key:
        raise ValueError(f"{flag} {env_var}: that environment variable is not set or empty")
    return key


class WireError(ValueError):
    """A request (or response) that does not follow the protocol: answered with an error frame."""


def packb(x: Any) -> bytes:
    return msgpack_numpy.packb(x)


def unpackb(data: bytes) -> Any:
    """A frame's value; every array is a writable copy (openpi's unpacker gives read-only views).

    An ``__ndarray__`` map is checked before openpi's ``unpack_array`` builds it: numeric dtypes only
    (numpy would build an object array over the raw bytes: pointers from the network) and a buffer that
    holds exactly the shape."""
    try:
        out = msgpack.unpackb(data, object_hook=_checked_array)
    except WireError:
        raise
    except Exception as err:  # truncated msgpack, a bad dtype string, a shape that does not fit the data ...
        raise WireError(f"not a msgpack frame of the protocol ({type(err).__name__}: {err})") from None
    return _writable(out)


def _checked_array(obj: dict) -> Any:
    if b"__ndarray__" in obj or b"__npgeneric__" in obj:
        dtype = np.dtype(obj[b"dtype"])
        if dtype.kind not in _KINDS or dtype.hasobject:
            raise WireError(f"array dtype {dtype} is not numeric")
        if b"__ndarray__" in obj:
            shape = obj[b"shape"]
            if not isinstance(shape, (list, tuple)) or not all(isinstance(n, int) and n >= 0 for n in shape):
                raise WireError("array shape must be a list of non-negative ints")
            if len(obj[b"data"]) != dtype.itemsize * math.prod(shape):
                raise WireError(f"array data of {len(obj[b'data'])} bytes does not hold shape {list(shape)} of {dtype}")
    return msgpack_numpy.unpack_array(obj)


def _writable(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        return np.array(x)
    if isinstance(x, dict):
        return {k: _writable(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_writable(v) for v in x]
    return x


# ---------------------------------------------------------------------- values
def array(x: Any, what: str) -> np.ndarray:
    """A numeric, finite array off the wire (scalars and lists of numbers are accepted too)."""
    if isinstance(x, (bool, int, float)):
        x = np.asarray(x)
    if isinstance(x, list):
        try:
            x = np.asarray(x)
        except ValueError:
            raise WireError(f"{what}: a ragged list") from None
    if not isinstance(x, (np.ndarray, np.generic)):
        raise WireError(f"{what}: expected an array, got {type(x).__name__}")
    x = np.asarray(x)
    if x.dtype.kind not in _KINDS:
        raise WireError(f"{what}: dtype {x.dtype} is not numeric")
    if x.dtype.kind == "f" and not np.all(np.isfinite(x)):
        raise WireError(f"{what}: non-finite values (NaN or inf)")
    return x


def obs_to_wire(obs: Any) -> dict[str, Any]:
    if not isinstance(obs, dict):
        raise WireError(f"an observation must be a dict of arrays, got {type(obs).__name__}")
    return {str(k): np.asarray(v) for k, v in obs.items()}


def obs_from_wire(x: Any, what: str = "obs") -> dict[str, np.ndarray]:
    if not isinstance(x, dict) or not x:
        raise WireError(f"{what}: expected a non-empty map of arrays")
    out = {}
    for k, v in x.items():
        if not isinstance(k, str):
            raise WireError(f"{what}: keys must be strings")
        out[k] = array(v, f"{what}[{k!r}]")
    return out


def _payload_to_wire(p: Any) -> Any:
    return {str(k): np.asarray(v) for k, v in p.items()} if isinstance(p, dict) else np.asarray(p)


def milestone_to_wire(m: Milestone | None) -> dict[str, Any] | None:
    if m is None:
        return None
    images = None if m.images is None else {str(k): np.asarray(v) for k, v in m.images.items()}
    return {"payload": _payload_to_wire(m.payload), "images": images, "index": m.index}


def milestone_from_wire(x: Any, what: str = "milestone") -> Milestone | None:
    if x is None:
        return None
    if not isinstance(x, dict) or "payload" not in x:
        raise WireError(f"{what}: expected a map with a payload")
    p = x["payload"]
    payload = obs_from_wire(p, f"{what}.payload") if isinstance(p, dict) else array(p, f"{what}.payload")
    images = x.get("images")
    if images is not None:
        images = obs_from_wire(images, f"{what}.images")
    index = x.get("index")
    if index is not None and (not isinstance(index, int) or isinstance(index, bool)):
        raise WireError(f"{what}.index: expected an int or nil")
    return Milestone(payload=payload, images=images, index=index)


def task_to_wire(task: TaskInfo | None) -> dict[str, Any] | None:
    if task is None:
        return None
    d = dataclasses.asdict(task)
    d["object_names"] = list(task.object_names)
    return d


def task_from_wire(x: Any) -> TaskInfo | None:
    if x is None:
        return None
    if not isinstance(x, dict):
        raise WireError("task: expected a map")
    try:
        mask = {k: None if x.get(k) is None else array(x[k], f"task.{k}").astype(bool) for k in _MASKS}
        return TaskInfo(
            suite=None if x.get("suite") is None else str(x["suite"]),
            task_id=None if x.get("task_id") is None else int(x["task_id"]),
            instruction=str(x.get("instruction", "")),
            object_names=tuple(str(n) for n in x.get("object_names") or ()),
            **mask,
        )
    except (TypeError, ValueError) as err:
        raise WireError(f"task: {err}") from None


_MASKS = ("object_mask", "articulation_mask")


def rng_to_wire(rng: np.random.Generator) -> dict[str, Any]:
    """A numpy Generator's exact state (128-bit integers as decimal strings: msgpack ints are 64-bit)."""
    return _ints_to_str(rng.bit_generator.state)


def rng_from_wire(x: Any) -> np.random.Generator:
    if not isinstance(x, dict) or x.get("bit_generator") != "PCG64":
        raise WireError("rng: expected the state of a PCG64 generator")
    try:
        g = np.random.Generator(np.random.PCG64())
        g.bit_generator.state = _str_to_ints(x)
    except (TypeError, ValueError, KeyError) as err:
        raise WireError(f"rng: {err}") from None
    return g


def _ints_to_str(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _ints_to_str(v) for k, v in x.items()}
    return str(x) if isinstance(x, int) and not isinstance(x, bool) else x


def _str_to_ints(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _str_to_ints(v) for k, v in x.items()}
    return int(x) if isinstance(x, str) and x.lstrip("-").isdigit() else x


def finite_float(x: Any, what: str) -> float:
    if not isinstance(x, (int, float)) or isinstance(x, bool) or not math.isfinite(x):
        raise WireError(f"{what}: expected a finite number")
    return float(x)
