"""The recovery-entry cache's files: a prefix's snapshot is served tagged with the physics its branches
run, so an exact board and a ``--physics-from trigger`` run share entries (their prefixes are both exact)."""

from __future__ import annotations

import json

import numpy as np
from fake_policies import DeterministicFake, FakeInjectEnv, fake_instance

from b2ff_gym.snapshot import SimSnapshot
from b2ff_policy.entry_cache import Entry, EntryCache
from b2ff_policy.harness import EvalConfig, _Draw
from b2ff_policy.rollout import Episode


def _snap(physics: str) -> SimSnapshot:
    return SimSnapshot(
        mj_state=np.arange(5.0),
        site_rgba=np.ones((2, 4), np.float32),
        controller={"kp": np.full(6, 150.0)},
        robot={},
        gripper_action=np.zeros(2),
        observables={"o": (0.002, 0.0, np.ones(3), True)},
        env_fields={"timestep": 12, "cur_time": 0.6, "done": False},
        extra={"suite": "Goal", "physics": physics},
    )


def test_entries_are_served_under_the_physics_of_their_branches(tmp_path):
    trigger = EvalConfig(physics="split", physics_from="trigger", entry_cache=str(tmp_path))
    exact = EvalConfig(entry_cache=str(tmp_path))
    inst, d = fake_instance(), _Draw(0, None, None)
    stored = EntryCache(tmp_path, DeterministicFake(), trigger, FakeInjectEnv())
    ep = Episode({"state": np.zeros(16, np.float32)}, {"recovery_entry": 3}, False, False, None, 3, 15, paused=True)
    stored.put(inst, d, Entry(_snap("split"), ep, {"t": 3}, 15, 1.5, True))
    manifest = json.loads(next(tmp_path.glob("*.json")).read_text())
    assert manifest["key"]["physics"] == "exact" and manifest["key"]["instance"]["id"] == inst["id"]
    board = EntryCache(tmp_path, DeterministicFake(), exact, FakeInjectEnv())  # the same prefix
    hit = board.get(inst, d, "exact")
    assert hit is not None and hit.snap.extra["physics"] == "exact" and hit.ep.paused and hit.shared
    assert hit.snap.mj_state.tobytes() == np.arange(5.0).tobytes() and hit.wrapper == {"t": 3}
    assert stored.get(inst, d, "split").snap.extra["physics"] == "split"
    split_board = EntryCache(tmp_path, DeterministicFake(), EvalConfig(physics="split"), FakeInjectEnv())
    assert split_board.get(inst, d, "split") is None  # a split prefix is another key
