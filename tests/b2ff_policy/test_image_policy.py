"""The example image-reading foresight policy (``b2ff_policy.examples.image_policy``): it conforms, and
``--policy b2ff_policy.examples.image_policy:make_policy`` runs a real leaderboard instance on rgb
observations, branched; the env that ``gym.make`` returns, unbranched, gives the same rows."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest

from b2ff_policy.checker import check_foresight_policy
from b2ff_policy.examples.image_policy import CAMERA, make_policy
from b2ff_policy.harness import EvalConfig, run_instance
from b2ff_policy.protocol import capabilities

ORACLE = "oracle"  # the candidate oracle (rules.CandidateOracle)

SPEC = "b2ff_policy.examples.image_policy:make_policy"


def test_example_conforms_and_declares_what_it_needs():
    p = make_policy("Object")
    rng = np.random.default_rng(0)
    obs = [{CAMERA: rng.integers(0, 255, (64, 64, 3), dtype=np.uint8)} for _ in range(2)]
    rep = check_foresight_policy(p, obs, "pick up the bowl")
    assert rep["chunk_length"] == 10 and rep["milestone_bytes"] > 192  # its codes, latent and image
    c = capabilities(p)
    assert (c.obs_mode, c.deterministic, c.needs_images, c.accepts_task) == ("rgb", True, True, True)
    with pytest.raises(KeyError, match="obs_mode='rgb'"):
        p.encode({"state": np.zeros(16)})  # a state-only env would not feed it


@pytest.mark.slow
@pytest.mark.ci_slow
def test_example_image_policy_on_a_real_leaderboard_instance(tmp_path):
    from b2ff_policy.leaderboard import LeaderboardConfig, run_leaderboard

    rules = ("no-fix", "random", ORACLE)
    ev = EvalConfig(rules=rules)
    cfg = LeaderboardConfig(suites=("Object",), n=1, eval=ev, policy=SPEC, workers=1, qualitative=0, out=tmp_path)
    sm = run_leaderboard(cfg)
    assert sm["missing_rows"] == 0 and sm["policies"] == {"Object": SPEC}
    rows = {r["rule"]: r for r in map(json.loads, (tmp_path / "episodes.jsonl").read_text().splitlines())}
    assert rows["no-fix"]["policy_fingerprint"]["policy"] == "toy-image-vla"
    assert all(r["branched"] and r["error"] is None for r in rows.values())  # deterministic: branched
    assert rows["no-fix"]["injected"] and len(rows[ORACLE]["labels"]) == len(rows[ORACLE]["candidate_indices"])
    # the env gym.make returns (OrderEnforcing around it), with the leaderboard's obs_mode and chunk
    from b2ff_gym.instances import load_instances
    from b2ff_policy.leaderboard import balanced

    inst = balanced(load_instances("Object", "test"), 1)[0]
    env = gym.make("B2FFLibero-Object-Inject-v0", obs_mode="rgb", action_chunk=10)
    try:
        # unbranched: each rule from reset, so the leaderboard's branched image rows are checked too
        cfg_off = EvalConfig(rules=("no-fix", "random"), branching="off")
        again = run_instance(env, make_policy("Object"), inst, cfg_off)
    finally:
        env.close()
    for r in again:
        for k in ("success", "sim_steps", "chosen_offset", "modes", "f"):
            assert r[k] == rows[r["rule"]][k], (r["rule"], k)
