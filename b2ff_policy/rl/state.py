"""A SAC run's resumable state without pickle: the policy's weights, each optimiser's moments, the entropy
coefficient, the replay buffer and the counters, as safetensors + npz + JSON (stable-baselines3's own zip
holds pickled objects)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

STATE_SCHEMA = "b2ff-residual-state/1"
BUFFER = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")


def exists(path: Path) -> bool:
    return (Path(path) / "state.json").exists()


def _optimizers(model: Any) -> dict[str, Any]:
    out = {"actor": model.actor.optimizer, "critic": model.critic.optimizer}
    if getattr(model, "ent_coef_optimizer", None) is not None:
        out["ent_coef"] = model.ent_coef_optimizer
    return out


def save(model: Any, path: Path, meta: dict[str, Any], counters: dict[str, Any], curve: list[dict]) -> None:
    """Write the state into ``path`` (the JSON last: a state without it is not one)."""
    import torch
    from safetensors.torch import save_file

    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    tensors = {f"policy.{k}": v.detach().clone().contiguous() for k, v in model.policy.state_dict().items()}
    if getattr(model, "log_ent_coef", None) is not None:
        tensors["log_ent_coef"] = model.log_ent_coef.detach().clone()
    groups = {}
    for name, opt in _optimizers(model).items():
        sd = opt.state_dict()
        groups[name] = sd["param_groups"]
        for idx, st in sd["state"].items():
            for k, v in st.items():
                tensors[f"opt.{name}.{idx}.{k}"] = torch.as_tensor(v).detach().clone().contiguous()
    save_file(tensors, str(path / "weights.safetensors"))
    buf = model.replay_buffer
    np.savez_compressed(path / "buffer.npz", **{k: getattr(buf, k) for k in BUFFER}, pos=buf.pos, full=buf.full)
    doc = {
        "schema": STATE_SCHEMA,
        "meta": meta,
        "num_timesteps": int(model.num_timesteps),
        "n_updates": int(model._n_updates),
        "param_groups": groups,
        "counters": counters,
        "curve": curve,
    }
    tmp = path / "state.json.tmp"
    tmp.write_text(json.dumps(doc, indent=1, default=str) + "\n")
    tmp.replace(path / "state.json")


def load(model: Any, path: Path, meta: dict[str, Any]) -> tuple[dict[str, Any], list[dict]]:
    """Put the state of ``path`` into a freshly made ``model`` of the same config; (counters, curve)."""
    import torch
    from safetensors.torch import load_file

    path = Path(path)
    doc = json.loads((path / "state.json").read_text())
    if doc.get("schema") != STATE_SCHEMA:
        raise ValueError(f"{path / 'state.json'} has schema {doc.get('schema')!r}, not {STATE_SCHEMA!r}")
    if doc["meta"] != json.loads(json.dumps(meta, default=str)):
        raise ValueError(f"{path} holds a run of other settings ({doc['meta']['config']}): use another --out")
    t = load_file(str(path / "weights.safetensors"))
    model.policy.load_state_dict({k[len("policy.") :]: v for k, v in t.items() if k.startswith("policy.")})
    if "log_ent_coef" in t:
        with torch.no_grad():
            model.log_ent_coef.copy_(t["log_ent_coef"])
    for name, opt in _optimizers(model).items():
        state: dict[int, dict[str, Any]] = {}
        prefix = f"opt.{name}."
        for k, v in t.items():
            if k.startswith(prefix):
                idx, key = k[len(prefix) :].split(".", 1)
                state.setdefault(int(idx), {})[key] = v
        opt.load_state_dict({"state": state, "param_groups": doc["param_groups"][name]})
    with np.load(path / "buffer.npz") as z:
        buf = model.replay_buffer
        for k in BUFFER:
            getattr(buf, k)[...] = z[k]
        buf.pos, buf.full = int(z["pos"]), bool(z["full"])
    model.num_timesteps, model._n_updates = doc["num_timesteps"], doc["n_updates"]
    return doc["counters"], doc["curve"]
