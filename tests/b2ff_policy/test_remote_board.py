"""The network changes nothing (real LIBERO, ci_slow): a leaderboard through ``b2ff serve`` equals the
in-process one row for row, one instance per suite; and the openpi adapter's frames are oriented as
openpi's LIBERO example orients raw LIBERO frames."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from b2ff_policy.harness import EvalConfig
from b2ff_policy.leaderboard import LeaderboardConfig, default_suites, run_leaderboard
from b2ff_policy.policies import PolicySpec

# the rules that touch every remote mode: predict (no-fix), bank + act (fixed-current), jitter
# (jittered-nominal), encode of o_f / C_f (visual-nearest), the learned rule, and the oracle's contexts
RULES = ("no-fix", "fixed-current", "jittered-nominal", "visual-nearest", "b2ff", "oracle")


@pytest.mark.slow
@pytest.mark.ci_slow
def test_a_board_through_b2ff_serve_equals_the_in_process_board(tmp_path):
    from b2ff_gym.jobs import load_done
    from b2ff_policy.remote.server import PolicyServer, ServeConfig
    from b2ff_policy.runs import row_differences, row_key, single_torch_thread

    suites = tuple(default_suites(PolicySpec.parse("reference")))
    base = LeaderboardConfig(suites=suites, n=1, workers=2, qualitative=0, eval=EvalConfig(rules=RULES))
    run_leaderboard(dataclasses.replace(base, out=tmp_path / "local"))
    with single_torch_thread(), PolicyServer(ServeConfig(policy="reference", suites=suites, port=0)) as srv:
        served = run_leaderboard(dataclasses.replace(base, policy=f"remote,uri={srv.uri}", out=tmp_path / "remote"))
        assert srv.connections >= len(suites)
    a = load_done(tmp_path / "local" / "episodes.jsonl", row_key)
    b = load_done(tmp_path / "remote" / "episodes.jsonl", row_key)
    assert len(a) == len(suites) * len(RULES) and len(b) == len(a)
    assert row_differences(a, b) == []
    assert all(r["policy_seconds"] > 0 for r in b.values() if not r["reused"])
    assert served["config"]["policy"].startswith("remote,uri=ws://127.0.0.1:")


@pytest.mark.slow
@pytest.mark.ci_slow
def test_openpi_frames_are_raw_libero_frames_turned_180_degrees(cached_env):
    from b2ff_policy.remote.openpi import openpi_image

    env = cached_env("B2FFLibero-Object-v0", obs_mode="rgb+state", camera_height=96, camera_width=96)
    obs, _ = env.reset(seed=0, options={"init_state_id": 0})
    raw = env.unwrapped._raw.env.sim.render(96, 96, camera_name="agentview")  # robosuite's raw frame (bottom-up)
    assert np.array_equal(obs["agentview_image"], raw[::-1])  # ours: upright
    example = np.ascontiguousarray(raw[::-1, ::-1])  # what openpi's examples/libero/main.py sends, before resizing
    assert np.array_equal(openpi_image(obs["agentview_image"], size=96), example)
