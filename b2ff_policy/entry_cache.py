"""The recovery-entry cache: a shared prefix (reset, nominal execution, the injection, up to the decision
point where the trigger fires) stored once, so that a board that adds a rule, a label run that adds
draws, or an environment that starts at the failure (App. B.1's recovery entry) starts there instead of
simulating the prefix again.

An entry holds everything a branch needs: the env snapshot at the recovery entry, o_f and the env's info,
the wrapper's episode state (H_f, the familiar-future bank, counters, the rules' rng, the record), the
prefix's step count and whether every noise draw shares it. C_f is the bank's candidates around f,
rebuilt by the branch. The policy's own episode state is what its ``reset`` gives: a deterministic policy's
calls do not change it (``protocol.ForesightPolicy``), so a hit resets the env and the policy exactly as
the prefix began, then puts the prefix's end state back. Rows with and without the cache are the same, bit
for bit, except that a hit row says ``entry_cached`` and counts no prefix steps or time.

Files: ``<dir>/<instance>-<key>.npz`` (``b2ff_gym.npz_tree``: no pickle) and ``.json`` beside it, the
manifest that names the key's fields in clear; the npz is renamed into place first, the manifest last.
The key covers what the prefix depends on: the policy fingerprint, the instance record, the prefix's
physics, the MuJoCo / robosuite / LIBERO versions, a hash of ``b2ff_gym``'s simulation source, the chunk
length, the trigger, the draw noise where it reaches the prefix, the observation mode and camera size, the
recovery protocol (M, Delta, |H_f|), the seeds, and the CPU (rows repeat bit for bit on one machine only).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from pathlib import Path
from typing import Any

import b2ff_gym
from b2ff_gym import npz_tree
from b2ff_gym.snapshot import SimSnapshot
from b2ff_policy.bank import FamiliarFutureBank
from b2ff_policy.policies import fingerprint
from b2ff_policy.protocol import Milestone, capabilities
from b2ff_policy.provenance import versions
from b2ff_policy.recovery import EpisodeRecord, RecoveryWrapper
from b2ff_policy.rollout import Episode
from b2ff_policy.runs import machine

ENTRY_SCHEMA = "b2ff-entry/1"
CACHED_TRIGGERS = ("controlled",)  # stateless triggers: a stateful one (online) would need its state too
# the simulation source a prefix depends on (a change there is another prefix)
_SIM_SOURCE = (
    "env.py",
    "inject.py",
    "fast_step.py",
    "osc.py",
    "snapshot.py",
    "failures.py",
    "options.py",
    "_libero.py",
)

npz_tree.register(Milestone)


@dataclasses.dataclass
class Entry:
    """A cached prefix: what ``harness._Prefix`` holds, and whether every noise draw shares it."""

    snap: Any  # the env snapshot at the recovery entry (None: the episode ended before the trigger)
    ep: Episode
    wrapper: dict[str, Any]  # wrapper_state
    new_sim_steps: int
    seconds: float
    shared: bool


def _sim_source_hash() -> str:

    root = Path(b2ff_gym.__file__).parent
    h = hashlib.sha256()
    for name in _SIM_SOURCE:
        p = root / name
        h.update(name.encode() + (p.read_bytes() if p.exists() else b""))
    return h.hexdigest()[:16]


_FINGERPRINTS: dict[int, tuple[Any, dict[str, Any]]] = {}


def _fingerprint(policy: Any) -> dict[str, Any]:
    """The policy's fingerprint, computed once per policy object (it hashes weights)."""
    hit = _FINGERPRINTS.get(id(policy))
    if hit is None or hit[0] is not policy:
        hit = (policy, fingerprint(policy))
        _FINGERPRINTS[id(policy)] = hit
    return hit[1]


def cacheable(config: Any) -> str | None:
    """Why a run of ``config`` (an ``EvalConfig``) cannot use the cache, or None when it can."""
    if config.trigger not in CACHED_TRIGGERS:
        return f"the {config.trigger} trigger keeps state the cache does not store"
    return None


def wrapper_state(w: RecoveryWrapper) -> dict[str, Any]:
    """The episode state ``RecoveryWrapper.fork`` copies, as a tree (the bank without its policy)."""
    if w.selection is not None or w.ctx is not None:
        raise ValueError("a wrapper in recovery is not a recovery entry (the prefix stops before it)")
    rec, bank = w.record, w.record.bank
    return {
        "t": w.t,
        "r": w.r,
        "fired": w.fired,
        "history": list(w.history),
        "observes": w.observes,
        "pending": w.pending,
        "rng": w.rng.bit_generator.state,
        "record": {
            "instruction": rec.instruction,
            "bank": None
            if bank is None
            else {
                "origin": bank.origin,
                "milestones": list(bank.milestones),
                "initial_size": bank.initial_size,
                "extended": bank.extended,
            },
            "modes": list(rec.modes),
            "recoveries": rec.recoveries,
            "bank_seconds": rec.bank_seconds,
            "policy_seconds": rec.policy_seconds,
            "trace": rec.trace,
        },
    }


def apply_wrapper_state(w: RecoveryWrapper, state: dict[str, Any]) -> None:
    """Put ``state`` (``wrapper_state``) into ``w``, a wrapper just reset for the same instance."""
    w.t, w.r, w.fired = state["t"], state["r"], state["fired"]
    w.selection, w.ctx = None, None
    w.history = list(state["history"])
    w.observes, w.pending = state["observes"], state["pending"]
    w.rng.bit_generator.state = state["rng"]
    rec = state["record"]
    bank = None
    if rec["bank"] is not None:
        b = rec["bank"]
        bank = FamiliarFutureBank(w.policy, b["origin"], b["milestones"])
        bank.initial_size, bank.extended = b["initial_size"], b["extended"]
    w.record = EpisodeRecord(
        rec["instruction"],
        bank,
        list(rec["modes"]),
        rec["recoveries"],
        rec["bank_seconds"],
        rec["policy_seconds"],
        trace=rec["trace"],
    )


class EntryCache:
    """Recovery entries of one policy under one configuration, in ``root``."""

    def __init__(self, root: str | Path, policy: Any, config: Any, env: Any) -> None:
        why = cacheable(config)
        if why is not None:
            raise ValueError(f"no recovery-entry cache: {why}")
        self.root = Path(root)
        caps = capabilities(policy)
        raw = getattr(env, "unwrapped", env)
        self.base = {
            "schema": ENTRY_SCHEMA,
            "policy": _fingerprint(policy)["sha"],
            "physics": config.env_physics(),
            "versions": {k: v for k, v in versions().items() if k in ("mujoco", "robosuite", "libero", "numpy")},
            "sim_source": _sim_source_hash(),
            "env": type(raw).__qualname__,
            "chunk": policy.chunk_length,
            "obs_mode": caps.obs_mode,
            "camera": list(getattr(raw, "camera_size", ()) or ()),
            "trigger": config.trigger,
            "recovery": _prefix_recovery(config.recovery),
            "seed": config.seed,
            "machine": dict(machine()),
        }

    def key(self, instance: dict[str, Any], draw: Any) -> dict[str, Any]:
        """The full key of ``instance``'s prefix in ``draw`` (a ``harness._Draw``)."""
        k = dict(self.base)
        k["instance"] = {kk: instance.get(kk) for kk in ("id", "suite", "task_id", "init_state_id", "failure")}
        # the prefix of a draw whose noise starts at the trigger is every draw's (noise-free); from the
        # start, or with seed draws, each draw has its own
        k["draw"] = draw.noise.reaching_prefix() if draw.noise is not None else {"policy_seed": draw.policy_seed}
        return k

    def _paths(self, key: dict[str, Any]) -> tuple[Path, Path]:
        sha = hashlib.sha256(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()[:20]
        stem = self.root / f"{key['instance']['id']}-{sha}"
        return stem.with_suffix(".npz"), stem.with_suffix(".json")

    def get(self, instance: dict[str, Any], draw: Any, physics: str) -> Entry | None:
        """The entry of ``instance``'s prefix in ``draw``, its snapshot tagged with the ``physics`` the
        branches will run: an entry is a prefix under the key's physics, whatever physics the run that
        stored it switched to at the entry (``--physics-from trigger``)."""
        key = self.key(instance, draw)
        npz, manifest = self._paths(key)
        if not manifest.exists():
            return None
        if json.loads(manifest.read_text()).get("key") != json.loads(json.dumps(key, default=str)):
            return None  # a hash collision or another schema: recompute
        t = npz_tree.load(npz)
        ep = Episode(**t["ep"])
        snap = t["snap"]
        if isinstance(snap, SimSnapshot) and snap.extra.get("physics", "exact") != physics:
            snap = dataclasses.replace(snap, extra={**snap.extra, "physics": physics})
        return Entry(snap, ep, t["wrapper"], int(t["new_sim_steps"]), float(t["seconds"]), bool(t["shared"]))

    def put(self, instance: dict[str, Any], draw: Any, entry: Entry) -> Path:
        key = self.key(instance, draw)
        npz, manifest = self._paths(key)
        tree = {
            "snap": entry.snap,
            "ep": {f.name: getattr(entry.ep, f.name) for f in dataclasses.fields(entry.ep)},
            "wrapper": entry.wrapper,
            "new_sim_steps": entry.new_sim_steps,
            "seconds": entry.seconds,
            "shared": entry.shared,
        }
        npz_tree.save(npz, tree)
        doc = {
            "schema": ENTRY_SCHEMA,
            "key": json.loads(json.dumps(key, default=str)),
            "file": npz.name,
            "bytes": npz.stat().st_size,
            "written": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }
        tmp = manifest.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(doc, indent=1) + "\n")
        tmp.replace(manifest)
        return npz


def stored_bytes(root: str | Path) -> int:
    """What the cache in ``root`` holds on disk."""
    return int(sum(p.stat().st_size for p in Path(root).glob("*") if p.is_file()))


def _prefix_recovery(recovery: Any) -> dict[str, Any]:
    """The recovery config as the prefix's key sees it: the bank's spacing only places the candidates
    around f, after the prefix ends, so it is left out (entries stay shared across spacings)."""
    d = dataclasses.asdict(recovery)
    d["bank"].pop("spacing", None)
    return d
