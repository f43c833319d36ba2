"""The residual RL baseline's policy: a frozen base policy plus a learned per-chunk correction once recovery
has started (issue "Recovery as an RL problem"; residual off-policy RL / Policy Decorator style).

    b2ff leaderboard --policy "residual,checkpoint=runs/residual/Object/final" --rules no-fix
    b2ff leaderboard --policy "residual,base=reference,kind=zero" --rules no-fix     # = reference's no-fix
    b2ff leaderboard --policy "residual,base=reference,kind=random,seed=0"          # the perturbation control

The residual r in [-1, 1]^4 (x, y, z, gripper) is scaled and added to every step of the base chunk
(``apply_residual``), from the decision point where the trigger fires on: before it the policy is the base
policy, bit for bit (the recovery envs start there too). It reads ``residual_obs``: the env's state, the
base chunk and, for a foresight base, the milestone the chunk was made for. The actor is a numpy MLP loaded
from safetensors + JSON (exported from stable-baselines3's SAC actor: no pickle, no torch at run time).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from safetensors.numpy import load_file, save_file

from b2ff_policy.policies import fingerprint, make_policy, source_hash
from b2ff_policy.protocol import ActionChunk, Milestone, Observation

RESIDUAL_DIM = 4  # (x, y, z, gripper)
GRIPPER = 6  # the gripper's index in a LIBERO action (x, y, z, roll, pitch, yaw, gripper)
DEFAULT_SCALE = 0.2  # action units (the env's [-1, 1] OSC deltas) per unit of residual
KINDS = ("learned", "zero", "random")
ACTOR_FILE, ACTOR_META = "actor.safetensors", "actor.json"
ACTOR_SCHEMA = "b2ff-residual-actor/1"


def residual_obs(obs: Observation, chunk: ActionChunk, milestone: Milestone | None) -> NDArray[np.float32]:
    """What the residual reads: the env's ``state`` and ``object_state``, the base chunk (L*7) and, where the
    base policy has one, its milestone's payload (an array payload; else nothing)."""
    if "state" not in obs:
        raise KeyError(
            "the residual reads the env's 'state' observation: make the env with obs_mode 'state' or 'rgb+state'"
        )
    parts = [np.asarray(obs["state"], np.float32).ravel()]
    if "object_state" in obs:
        parts.append(np.asarray(obs["object_state"], np.float32).ravel())
    parts.append(np.asarray(chunk, np.float32).ravel())
    if milestone is not None and isinstance(milestone.payload, np.ndarray):
        parts.append(np.asarray(milestone.payload, np.float32).ravel())
    return np.concatenate(parts)


def apply_residual(chunk: ActionChunk, residual: Any, scale: float) -> ActionChunk:
    """``chunk`` with ``scale * residual`` added to every step's x, y, z and gripper, clipped to [-1, 1]; a zero
    residual returns ``chunk`` itself (bit for bit)."""
    r = np.asarray(residual, np.float32).reshape(RESIDUAL_DIM)
    if not np.any(r):
        return chunk
    out = np.array(chunk, np.float32, copy=True)
    out[:, :3] += scale * r[:3]
    out[:, GRIPPER] += scale * r[3]
    return np.clip(out, -1.0, 1.0)


class Actor:
    """SAC's deterministic actor as numpy: tanh(mu(relu MLP(x)))."""

    def __init__(self, layers: list[tuple[NDArray[np.float32], NDArray[np.float32]]], meta: dict[str, Any]) -> None:
        self.layers, self.meta = layers, meta

    @property
    def obs_dim(self) -> int:
        return int(self.layers[0][0].shape[1])

    def __call__(self, x: NDArray[np.float32]) -> NDArray[np.float32]:
        h = np.asarray(x, np.float32)
        if h.shape != (self.obs_dim,):
            raise ValueError(f"the actor reads {self.obs_dim} features, got shape {h.shape} (another base or suite?)")
        for w, b in self.layers[:-1]:
            h = np.maximum(h @ w.T + b, 0.0)
        w, b = self.layers[-1]
        return np.tanh(h @ w.T + b).astype(np.float32)

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        tensors = {}
        for i, (w, b) in enumerate(self.layers):
            tensors[f"layer{i}.weight"], tensors[f"layer{i}.bias"] = np.ascontiguousarray(w), np.ascontiguousarray(b)
        save_file(tensors, str(path / ACTOR_FILE))
        (path / ACTOR_META).write_text(json.dumps({"schema": ACTOR_SCHEMA, **self.meta}, indent=1) + "\n")
        return path

    @classmethod
    def load(cls, path: str | Path) -> Actor:
        path = Path(path)
        if not (path / ACTOR_META).exists():
            raise FileNotFoundError(f"{path} has no {ACTOR_META}: not a residual checkpoint (b2ff train-residual)")
        meta = json.loads((path / ACTOR_META).read_text())
        if meta.get("schema") != ACTOR_SCHEMA:
            raise ValueError(f"{path / ACTOR_META} has schema {meta.get('schema')!r}, not {ACTOR_SCHEMA!r}")
        t = load_file(str(path / ACTOR_FILE))
        n = len([k for k in t if k.endswith(".weight")])
        return cls([(t[f"layer{i}.weight"], t[f"layer{i}.bias"]) for i in range(n)], meta)

    def sha(self) -> str:
        h = hashlib.sha256()
        for w, b in self.layers:
            h.update(w.tobytes() + b.tobytes())
        return h.hexdigest()[:16]


def actor_from_sb3(model: Any, meta: dict[str, Any]) -> Actor:
    """The numpy actor of a stable-baselines3 SAC model (its ``actor.latent_pi`` Linear layers and ``mu``)."""
    import torch

    linears = [m for m in model.actor.latent_pi if isinstance(m, torch.nn.Linear)] + [model.actor.mu]
    acts = [type(m).__name__ for m in model.actor.latent_pi if not isinstance(m, torch.nn.Linear)]
    if any(a != "ReLU" for a in acts):
        raise ValueError(f"the actor's activations are {acts}: the numpy actor runs ReLU only")
    layers = [
        (m.weight.detach().cpu().numpy().astype(np.float32), m.bias.detach().cpu().numpy().astype(np.float32))
        for m in linears
    ]
    return Actor(layers, meta)


def _array(t: Any) -> NDArray[np.float32]:
    return t.detach().cpu().numpy().astype(np.float32)


class ResidualPolicy:
    """A base policy with a residual added once recovery has started (``predict_recovering``); everything
    else is the base's. Deterministic when the base is: the random control draws from a hash of the
    observation, so it forks and repeats like the base."""

    def __init__(self, base: Any, kind: str, scale: float, actor: Actor | None = None, seed: int = 0) -> None:
        if kind not in KINDS:
            raise ValueError(f"residual kind {kind!r} is not one of {', '.join(KINDS)}")
        if (kind == "learned") != (actor is not None):
            raise ValueError("a learned residual needs its checkpoint (checkpoint=DIR); zero / random take none")
        self.base, self.kind, self.scale, self.actor, self.seed = base, kind, float(scale), actor, int(seed)

    def __getattr__(self, name: str) -> Any:  # the base policy's members (chunk_length, imagine, encode, ...)
        if name == "base":
            raise AttributeError(name)
        return getattr(self.base, name)

    def residual(self, obs: Observation, chunk: ActionChunk, milestone: Milestone | None) -> NDArray[np.float32]:
        """r in [-1, 1]^4 for the base's chunk at ``obs``."""
        if self.kind == "zero":
            return np.zeros(RESIDUAL_DIM, np.float32)
        x = residual_obs(obs, chunk, milestone)
        if self.kind == "random":
            h = hashlib.sha256(np.float32(self.seed).tobytes() + x.tobytes()).digest()
            return (
                np.random.default_rng(int.from_bytes(h[:8], "little")).uniform(-1, 1, RESIDUAL_DIM).astype(np.float32)
            )
        assert self.actor is not None
        return self.actor(x)

    def predict_recovering(self, obs: Observation) -> tuple[Milestone, ActionChunk]:
        """The base's (milestone, chunk) with the residual added: what the ``RecoveryWrapper`` asks once the
        trigger has fired (``protocol.ActsInRecovery``)."""
        m, a = self.base.predict(obs)
        return m, apply_residual(a, self.residual(obs, a, m), self.scale)

    def fingerprint(self) -> dict[str, Any]:

        out = {
            "residual": self.kind,
            "scale": self.scale,
            "base": fingerprint(self.base),
            "code": source_hash(ResidualPolicy),
        }
        if self.actor is not None:
            out["actor"] = self.actor.sha()
        if self.kind == "random":
            out["seed"] = self.seed
        return out


def make_residual(
    suite: str,
    checkpoint: str | Path | None = None,
    base: str | None = None,
    kind: str | None = None,
    scale: float | None = None,
    seed: int = 0,
) -> ResidualPolicy:
    """``residual,checkpoint=DIR`` (a ``b2ff train-residual`` actor: its base and scale from its JSON), or
    ``residual,base=SPEC,kind=zero|random[,scale=S,seed=N]`` (the controls)."""
    kind = kind or ("learned" if checkpoint is not None else None)
    if kind is None:
        raise ValueError("residual: give checkpoint=DIR (a trained residual) or kind=zero / kind=random")
    actor = None
    if kind == "learned":
        if checkpoint is None:
            raise ValueError("residual,kind=learned needs checkpoint=DIR")
        actor = Actor.load(checkpoint)
        trained = actor.meta.get("base")
        if base is not None and base != trained:
            raise ValueError(f"{checkpoint} was trained on base {trained!r}, not {base!r}")
        if actor.meta.get("suite") not in (None, suite):
            raise ValueError(f"{checkpoint} was trained on {actor.meta['suite']}, not {suite}")
        base = trained
        if scale is not None and float(scale) != float(actor.meta["scale"]):
            raise ValueError(f"{checkpoint} was trained at scale {actor.meta['scale']}, not {scale}")
        scale = float(actor.meta["scale"])
    elif checkpoint is not None:
        raise ValueError(f"residual,kind={kind} takes no checkpoint")
    base_policy = make_policy(base or "reference", suite)
    if actor is not None and actor.meta.get("base_sha") not in (None, fingerprint(base_policy)["sha"]):
        raise ValueError(
            f"{checkpoint} was trained on another version of base {base!r} (fingerprint {actor.meta['base_sha']}, "
            f"now {fingerprint(base_policy)['sha']})"
        )
    return ResidualPolicy(base_policy, kind, DEFAULT_SCALE if scale is None else float(scale), actor, seed)
