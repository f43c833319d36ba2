"""``ReferencePolicy``: the trained reference foresight policy behind the ``ForesightPolicy`` protocol.

State-based (reads ``obs["state"]`` and ``obs["object_state"]`` of a B2FF LIBERO env made with
``obs_mode="state"``; no camera, no renderer). A milestone's payload is the predicted (F,) float32
feature vector one chunk ahead (see ``features.py``): about 0.1-0.4 KiB, so a 12-milestone bank is a
few KiB.
"""

from __future__ import annotations

import difflib
import json
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from b2ff_gym.suites import unpad_object_state
from b2ff_policy.protocol import ActionChunk, Milestone, TaskInfo
from b2ff_policy.reference.features import FeatureSpec

CHECKPOINTS = Path(__file__).resolve().parent.parent / "checkpoints"  # shipped: checkpoints/<suite>/


def shipped_checkpoint(suite: str) -> Path:
    """The committed checkpoint dir of a suite (``Object``/``libero_object``...); a clear error if none."""
    from b2ff_gym.suites import get_suite

    name = get_suite(suite).name
    path = CHECKPOINTS / name
    if not (path / "config.json").exists():
        have = sorted(p.name for p in CHECKPOINTS.iterdir() if (p / "config.json").exists())
        raise FileNotFoundError(
            f"no shipped reference-policy checkpoint for {name} (shipped: {', '.join(have) or 'none'}); "
            f"train one with `b2ff train-policy --suite {name}` and pass its directory"
        )
    return path


def checkpoint_fingerprint(path: str | Path) -> str:
    """16 hex digits of the SHA-256 of a checkpoint's weights and config: which version of a directory ran."""
    import hashlib

    h = hashlib.sha256()
    for name in ("config.json", "model.safetensors"):
        f = Path(path) / name
        if f.exists():
            h.update(f.read_bytes())
    return h.hexdigest()[:16]


class ReferencePolicy:
    """Load with ``ReferencePolicy.load(checkpoint_dir)``; then ``reset(instruction)`` per episode."""

    deterministic = True  # plain feed-forward networks: shared-prefix branching is exact

    obs_mode = "state"  # reads obs["state"] and obs["object_state"]: the env needs no renderer

    def __init__(self, net: Any, meta: dict[str, Any], path: Path | None = None) -> None:
        import torch

        self.net = net.eval()
        self.meta = meta
        self.suite: str = meta["suite"]
        self.spec = FeatureSpec(**meta["features"])
        self.instructions: list[str] = list(meta["instructions"])
        self.task_counts = {int(t): tuple(c) for t, c in meta["task_counts"].items()}
        self.chunk_length: int = int(meta["model"]["chunk_length"])
        self.feature_dim: int = self.spec.dim
        self.task_id: int | None = None
        self._torch = torch
        self._mu = net.mu.numpy().astype(np.float32)
        self._sd = net.sd.numpy().astype(np.float32)
        self.path = path

    # ------------------------------------------------------------------ loading
    @classmethod
    def load(cls, path: str | Path) -> ReferencePolicy:
        from safetensors.torch import load_file

        from b2ff_policy.reference.model import ModelConfig, build_net

        path = Path(path)
        if not (path / "config.json").exists() or not (path / "model.safetensors").exists():
            raise FileNotFoundError(f"{path} is not a reference-policy checkpoint (config.json + model.safetensors)")
        meta = json.loads((path / "config.json").read_text())
        net = build_net(ModelConfig(**meta["model"]))
        net.load_state_dict(load_file(str(path / "model.safetensors")))
        return cls(net, meta, path)

    def fingerprint(self) -> dict[str, Any]:
        """Which version ran (``protocol.Fingerprinted``): the checkpoint's files (not their path, so
        clones agree) and the policy's code."""
        from b2ff_policy.policies import source_hash
        from b2ff_policy.reference import features, model

        return {
            "policy": "reference",
            "suite": self.suite,
            "weights": None if self.path is None else checkpoint_fingerprint(self.path),
            "code": source_hash(ReferencePolicy) + source_hash(model) + source_hash(features),
        }

    # ------------------------------------------------------------------ protocol
    def reset(self, instruction: str, *, seed: int | None = None, task: TaskInfo | None = None) -> None:
        """Select the task of ``instruction`` (one of the suite's; the networks are deterministic, so
        ``seed`` changes nothing). With ``task``, its suite and task id must agree with the checkpoint."""
        if task is not None and task.suite is not None and task.suite != self.suite:
            raise ValueError(f"this checkpoint is a {self.suite} policy, the episode is a {task.suite} task")
        if instruction not in self.instructions:
            close = difflib.get_close_matches(instruction, self.instructions, n=1)
            hint = f"; closest: {close[0]!r}" if close else ""
            raise ValueError(f"instruction {instruction!r} is not a {self.suite} task of this checkpoint{hint}")
        self.task_id = self.instructions.index(instruction)

    def features(self, obs: dict[str, NDArray[Any]]) -> NDArray[np.float32]:
        """(F,) features of an env observation (exact or suite-padded ``object_state``)."""
        t = self._task()
        n_obj, n_j = self.task_counts[t]
        try:
            obj = unpad_object_state(
                np.asarray(obs["object_state"], np.float32), n_obj, n_j, self.spec.n_slots, self.spec.n_joints
            )
        except ValueError as err:
            raise ValueError(f"task {t} of {self.suite}: {err}") from None
        return self.spec(obs["state"], obj, n_obj, n_j)[0]

    def milestone_from_obs(self, obs: dict[str, NDArray[Any]]) -> Milestone:
        return Milestone(payload=self.features(obs), index=0)

    def imagine(self, milestone: Milestone) -> Milestone:
        with self._torch.no_grad():
            x = self._torch.from_numpy(np.asarray(milestone.payload, np.float32))[None]
            nxt = self.net.future(x, self._task_tensor())[0].numpy()
        idx = None if milestone.index is None else milestone.index + 1
        return Milestone(payload=nxt.astype(np.float32), index=idx)

    def act(self, obs: dict[str, NDArray[Any]], milestone: Milestone) -> ActionChunk:
        return self._act(self.features(obs), np.asarray(milestone.payload, np.float32))

    def predict(self, obs: dict[str, NDArray[Any]]) -> tuple[Milestone, ActionChunk]:
        x = self.features(obs)
        v = self.imagine(Milestone(payload=x)).payload
        return Milestone(payload=v), self._act(x, v)

    def encode(self, x: dict[str, NDArray[Any]] | Milestone) -> NDArray[np.float32]:
        """Normalised features: the same space for observations and milestones."""
        f = np.asarray(x.payload, np.float32) if isinstance(x, Milestone) else self.features(x)
        return ((f - self._mu) / self._sd).astype(np.float32)

    # ------------------------------------------------------------------ display
    def render_milestone(self, env: Any, milestone: Milestone, like: dict[str, NDArray[Any]]) -> dict[str, Any]:
        """Images of a milestone: its predicted eef pose, gripper, object poses and articulation joints
        written into ``env``'s sim (``B2FFLiberoEnv.render_state``; the arm reaches the eef pose by IK
        from the joints of observation ``like``). For display only (the bank filmstrip)."""
        n_obj, n_j = self.task_counts[self._task()]
        state, obj = self.spec.to_pose(milestone.payload, n_obj, n_j, np.asarray(like["state"])[9:16])
        return env.render_state(state, obj)

    # ------------------------------------------------------------------ internals
    def _task(self) -> int:
        if self.task_id is None:
            raise RuntimeError("call reset(instruction) before using the policy")
        return self.task_id

    def _task_tensor(self) -> Any:
        return self._torch.tensor([self._task()], dtype=self._torch.long)

    def _act(self, x: NDArray[np.float32], v: NDArray[np.float32]) -> ActionChunk:
        t = self._torch
        with t.no_grad():
            a = self.net.actions(t.from_numpy(x)[None], t.from_numpy(v)[None], self._task_tensor())[0].numpy()
        return np.clip(a, -1.0, 1.0).astype(np.float32)
