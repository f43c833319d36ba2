"""``--policy openpi,uri=ws://host:8000``: any openpi policy server, actions only.

    uv run scripts/serve_policy.py --env LIBERO                  # on the GPU box (openpi's own server)
    b2ff leaderboard --policy openpi,uri=ws://gpu-box:8000 --suites Goal   # no-fix on the -Inject- envs

An openpi VLA generates actions and no milestones, so it runs ``no-fix`` (the failure-injected
benchmark without recovery) and no rule that needs a familiar-future bank. Each decision point sends
the observation of openpi's LIBERO example (``examples/libero/main.py``):

    observation/image        agent-view camera, 224 x 224 uint8 (resize_with_pad of a 256 px frame)
    observation/wrist_image  wrist camera, likewise
    observation/state        (8,) eef position, eef axis-angle, gripper qpos
    prompt                   the task's instruction

Orientation: the example rotates raw LIBERO frames by 180 degrees (``img[::-1, ::-1]``) because
robosuite's raw frames are bottom-up (``robosuite.macros.IMAGE_CONVENTION = "opengl"``). Our env's
frames are already upright (``raw[::-1]``, ``b2ff_gym.render``), so the example's image is ours
mirrored left-right: ``ours[:, ::-1]``. The first ``chunk_length`` actions of the answer's chunk run
(the example's ``replan_steps = 5``), clipped to [-1, 1] as LIBERO's controller clips them.
"""

from __future__ import annotations

import hashlib
import json
from typing import Any

import numpy as np

from b2ff_policy.protocol import ActionChunk, Observation, TaskInfo
from b2ff_policy.remote.client import Connection, RemoteError
from b2ff_policy.remote.wire import MAX_MESSAGE_BYTES, api_key_from

IMAGE_SIZE = 224  # openpi's LIBERO example: resize_with_pad(img, 224, 224)
CAMERA_SIZE = 256  # and the size it renders LIBERO's cameras at


def quat2axisangle(quat: np.ndarray) -> np.ndarray:
    """(3,) axis-angle of an (x, y, z, w) quaternion, as robosuite's ``transform_utils.quat2axisangle``."""
    q = np.asarray(quat, np.float64).copy()
    q[3] = np.clip(q[3], -1.0, 1.0)
    den = np.sqrt(1.0 - q[3] * q[3])
    if np.isclose(den, 0.0):
        return np.zeros(3)
    return (q[:3] * 2.0 * np.arccos(q[3])) / den


def openpi_image(image: np.ndarray, size: int = IMAGE_SIZE) -> np.ndarray:
    """One of our upright (H, W, 3) uint8 frames as openpi's LIBERO example feeds it: mirrored, padded to
    a square and resized to ``size`` (openpi_client.image_tools.resize_with_pad)."""
    from openpi_client import image_tools

    img = np.ascontiguousarray(np.asarray(image, np.uint8)[:, ::-1])
    return image_tools.convert_to_uint8(image_tools.resize_with_pad(img, size, size))


def openpi_state(state: np.ndarray) -> np.ndarray:
    """(8,) openpi LIBERO state from our ``state`` (eef_pos 3, eef_quat 4 (xyzw), gripper_qpos 2, joints 7)."""
    s = np.asarray(state, np.float64)
    return np.concatenate([s[0:3], quat2axisangle(s[3:7]), s[7:9]]).astype(np.float32)


def openpi_observation(obs: Observation, prompt: str, size: int = IMAGE_SIZE) -> dict[str, Any]:
    """The request of openpi's LIBERO example for one of our observations (``obs_mode="rgb+state"``)."""
    return {
        "observation/image": openpi_image(obs["agentview_image"], size),
        "observation/wrist_image": openpi_image(obs["wrist_image"], size),
        "observation/state": openpi_state(obs["state"]),
        "prompt": prompt,
    }


class OpenPIPolicy:
    """An actions-only ``Policy`` over an openpi websocket server (``ActionPolicy``: no bank, no-fix only)."""

    actions_only = True
    obs_mode = "rgb+state"
    obs_keys = ("agentview_image", "wrist_image", "state")

    def __init__(
        self,
        connection: Connection,
        *,
        chunk_length: int = 5,
        image_size: int = IMAGE_SIZE,
        camera_size: int = CAMERA_SIZE,
        deterministic: bool = False,
        clip: bool = True,
    ) -> None:
        if chunk_length < 1:
            raise ValueError(f"chunk_length must be >= 1, got {chunk_length}")
        self.conn = connection
        self.chunk_length, self.image_size, self.camera_size = int(chunk_length), int(image_size), int(camera_size)
        self.deterministic, self.clip = bool(deterministic), bool(clip)
        self.prompt = ""

    def reset(self, instruction: str, *, seed: int | None = None, task: TaskInfo | None = None) -> None:
        self.prompt = instruction  # openpi's client reset() does nothing: the prompt goes with each request

    def predict(self, obs: Observation) -> tuple[None, ActionChunk]:
        out = self.conn.call(openpi_observation(obs, self.prompt, self.image_size))
        a = out.get("actions")
        if not isinstance(a, np.ndarray) or a.ndim != 2 or a.shape[1] < 7:
            shape = getattr(a, "shape", type(a).__name__)
            raise RemoteError(f"{self.conn.uri} answered actions of shape {shape}, expected (H, 7)")
        if len(a) < self.chunk_length:
            raise RemoteError(f"{self.conn.uri} answered {len(a)} actions, fewer than chunk_length={self.chunk_length}")
        a = np.asarray(a[: self.chunk_length, :7], np.float32)
        return None, np.clip(a, -1.0, 1.0) if self.clip else a

    def fingerprint(self) -> dict[str, Any]:
        """The server's metadata (what an openpi server says of its model) and this adapter's settings."""
        meta = json.dumps(self.conn.metadata, sort_keys=True, default=str).encode()
        return {
            "policy": "openpi",
            "server_metadata": hashlib.sha256(meta).hexdigest()[:16],
            "chunk_length": self.chunk_length,
            "image_size": self.image_size,
            "camera_size": self.camera_size,
            "clip": self.clip,
        }

    def close(self) -> None:
        self.conn.close()


def make_openpi(
    suite: str,
    uri: str,
    chunk_length: int = 5,
    api_key_env: str | None = None,
    timeout: float = 60.0,
    retries: int = 5,
    image_size: int = IMAGE_SIZE,
    camera_size: int = CAMERA_SIZE,
    deterministic: bool = False,
    clip: bool = True,
) -> OpenPIPolicy:
    """The ``openpi`` policy spec: ``openpi,uri=ws://host:port[,chunk_length=5,api_key_env=VAR]``."""
    conn = Connection(
        uri, api_key=api_key_from(api_key_env), timeout=timeout, retries=retries, max_message_bytes=MAX_MESSAGE_BYTES
    )
    return OpenPIPolicy(
        conn,
        chunk_length=chunk_length,
        image_size=image_size,
        camera_size=camera_size,
        deterministic=deterministic,
        clip=clip,
    )
