"""The recovery-entry cache on a real LIBERO instance and the reference policy: a board that starts from a
cached entry gives the rows and the oracle's context of one that simulated the prefix, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from b2ff_gym.env import B2FFLiberoEnv
from b2ff_gym.instances import load_instances
from b2ff_policy.entry_cache import stored_bytes
from b2ff_policy.harness import EvalConfig, run_instance
from b2ff_policy.policies import make_policy
from b2ff_policy.protocol import env_kwargs

BOOKKEEPING = ("seconds", "policy_seconds", "bank_seconds", "select_seconds", "new_sim_steps", "entry_cached")


@pytest.mark.slow
@pytest.mark.ci_slow
def test_a_cached_entry_gives_the_rows_of_a_simulated_prefix(tmp_path):
    policy = make_policy("reference", "Goal")
    inst = next(i for i in load_instances("Goal", "train") if i["failure"]["type"] == "object_xy")
    env = B2FFLiberoEnv("Goal", inject=True, physics="split", **env_kwargs(policy))
    cfg = EvalConfig(rules=("no-fix", "fixed-current", "oracle"), draws=2, physics="split", entry_cache=str(tmp_path))
    try:
        first = run_instance(env, policy, inst, cfg, want_context=True)
        assert len(list(tmp_path.glob("*.npz"))) == 1 and 0 < stored_bytes(tmp_path) < 2_000_000
        env.reset(seed=0, options={"task_id": (inst["task_id"] + 1) % 10, "init_state_id": 0})  # elsewhere
        again = run_instance(env, policy, inst, cfg, want_context=True)
    finally:
        env.close()
    assert all(r.get("entry_cached") for r in again) and not any(r.get("entry_cached") for r in first)
    for a, b in zip(first, again, strict=True):
        ctx_a, ctx_b = a.pop("_context", None), b.pop("_context", None)
        assert {k: v for k, v in a.items() if k not in BOOKKEEPING} == {
            k: v for k, v in b.items() if k not in BOOKKEEPING
        }
        if ctx_a is not None:
            assert ctx_a.keys() == ctx_b.keys()
            for k in ctx_a:
                assert np.asarray(ctx_a[k]).tobytes() == np.asarray(ctx_b[k]).tobytes(), k
    assert first[0]["f"] is not None  # the trigger fired: the rows branched from the entry
