"""The board's statistics on hand-made tables where the answer is known: the paired sign-flip test,
bootstrap intervals, both ceiling estimates and the oracles, and the board over draws."""

from __future__ import annotations

import math

import numpy as np
import pytest

from b2ff_policy import board_render, stats
from b2ff_policy.board import report
from b2ff_policy.harness import EvalConfig
from b2ff_policy.leaderboard import LeaderboardConfig


def test_coin_flip_candidates_have_a_ceiling_near_half_and_a_draw0_oracle_near_97():
    rng = np.random.default_rng(0)
    tables = [rng.random((8, 5)) < 0.5 for _ in range(400)]  # 400 contexts, 8 draws, 5 fair coins
    assert stats.oracle_draw0(tables) == pytest.approx(1 - 0.5**5, abs=0.03)
    assert stats.oracle_over_draws(tables) == pytest.approx(1 - 0.5**5, abs=0.02)
    assert stats.ceiling_lodo(tables) == pytest.approx(0.5, abs=0.03)  # no option is better in expectation
    assert 0.5 < stats.ceiling_plug_in(tables) < 0.8  # the max of noisy means: biased high
    assert stats.flip_share(tables) == pytest.approx(1 - 2 * 0.5**8, abs=0.02)


def test_a_context_with_one_reliable_option_has_the_ceiling_at_that_option():
    t = np.array([[1, 0, 1], [1, 1, 0], [1, 0, 0], [1, 0, 1]], bool)  # option 0 always succeeds
    assert stats.lodo_value(t) == 1.0 and stats.ceiling_plug_in([t]) == 1.0
    assert stats.flip_share([t]) == pytest.approx(2 / 3)
    # leave-one-draw-out with ties averaged: options 0 and 1 each succeed on 2 of 3 other draws
    u = np.array([[1, 0], [1, 1], [0, 1], [0, 0]], bool)
    # held out 0: rest means (1/3, 2/3) -> option 1 -> 0; held out 1: (1/3, 1/3) tie -> (1+1)/2;
    # held out 2: (2/3, 1/3) -> option 0 -> 0; held out 3: (2/3, 2/3) tie -> 0
    assert stats.lodo_value(u) == pytest.approx((0 + 1 + 0 + 0) / 4)
    assert math.isnan(stats.lodo_value(u[:1])) and math.isnan(stats.ceiling_lodo([u[:1]]))
    np.testing.assert_array_equal(stats.with_column(u, [1, 0, 0, 1])[:, 2], [1, 0, 0, 1])
    with pytest.raises(ValueError, match="column of 3 draws"):
        stats.with_column(u, [1, 0, 0])


def test_sign_flip_test_and_bootstrap_intervals():
    assert stats.sign_flip_test([0.0, 0.0]) == 1.0 and stats.sign_flip_test([]) == 1.0
    # 10 instances all +1: only the all-plus (and all-minus) of 2^10 sign patterns are as extreme
    p = stats.sign_flip_test([1.0] * 10, flips=100_000, seed=0)
    assert p == pytest.approx(2 / 1024, abs=0.001)
    assert stats.sign_flip_test([1.0, -1.0] * 10) == 1.0 or stats.sign_flip_test([1.0, -1.0] * 10) > 0.9
    assert stats.sign_flip_test([0.5, -0.25, 0.75], seed=3) == stats.sign_flip_test([0.5, -0.25, 0.75], seed=3)
    lo, hi = stats.bootstrap_ci([0.0] * 50 + [1.0] * 50, resamples=4000)
    assert lo == pytest.approx(0.5 - 1.96 * 0.05, abs=0.03) and hi == pytest.approx(0.5 + 1.96 * 0.05, abs=0.03)
    assert stats.bootstrap_ci([0.3] * 5) == (pytest.approx(0.3), pytest.approx(0.3))
    assert all(math.isnan(x) for x in stats.bootstrap_ci([]))


def _rows(n_inst: int, k: int, outcome) -> dict:
    """Board rows of rules no-fix, fixed-current and the oracle over ``k`` draws; ``outcome(i, rule, j)``."""
    done = {}
    for i in range(n_inst):
        for j in range(k):
            labels = [bool(outcome(i, f"c{c}", j)) for c in range(3)]
            for rule in ("no-fix", "fixed-current", "oracle"):
                ok = any(labels) if rule == "oracle" else labels[1] if rule == "fixed-current" else outcome(i, rule, j)
                row = {"instance": f"x-{i}", "rule": rule, "type": "object_xy", "success": bool(ok), "injected": True}
                row |= {"sim_steps": 10, "draw": j, "machine": {"cpu": "test", "simd": "none"}}
                if rule == "oracle":
                    row |= {"labels": labels, "candidate_sim_steps": [10, 10, 10]}
                done[("ck", f"x-{i}", rule, 0, j)] = row
    return done


def test_the_board_over_draws_pairs_instances_and_reports_the_ceiling(tmp_path):
    k, n = 4, 40

    # candidate 1 (= fixed-current) always succeeds on even instances; no-fix on draw 0 only
    def outcome(i, rule, j):
        if rule == "no-fix":
            return j == 0
        return rule == "c1" and i % 2 == 0

    cfg = LeaderboardConfig(out=tmp_path, suites=("Object",), eval=EvalConfig(draws=k), oracle_draws=True)
    insts = {"Object": [{"id": f"x-{i}", "failure": {"type": "object_xy"}} for i in range(n)]}
    rules = ("no-fix", "fixed-current", "oracle")
    sm = report(["Object"], {"Object": "ck"}, insts, rules, _rows(n, k, outcome), seed=cfg.eval.seed, draws=k)
    board_render.write(cfg.out, sm)
    assert sm["cells"]["no-fix"]["Object/all"]["rate"] == 1.0  # draw 0 alone: no-fix always succeeds
    assert sm["over_draws"]["no-fix"]["Object"]["rate"] == pytest.approx(0.25)
    assert sm["over_draws"]["fixed-current"]["Object"]["rate"] == pytest.approx(0.5)
    d = sm["paired_vs_no_fix"]["fixed-current"]["Object"]
    assert d["diff"] == pytest.approx(0.25) and d["pairs"] == n and d["p"] < 0.05 and d["lo"] < 0.25 < d["hi"]
    assert sm["mcnemar_vs_no_fix"]["fixed-current"]["Object"]["no_fix_only"] == 20  # draw 0 says the opposite
    c = sm["ceilings"]["Object"]
    assert c["C_f"]["ceiling_lodo"] == pytest.approx(0.5) and c["C_f"]["ceiling_plug_in"] == pytest.approx(0.5)
    assert c["C_f"]["oracle_draw0"] == pytest.approx(0.5) and c["C_f"]["flip_share"] == 0.0
    # with no-fix as an option: on odd instances it succeeds in 1 of 4 draws
    assert c["C_f+no-fix"]["ceiling_plug_in"] == pytest.approx(0.5 + 0.5 * 0.25)
    assert c["C_f+no-fix"]["oracle_draw0"] == 1.0 and c["C_f+no-fix"]["flip_share"] == pytest.approx(40 / 160)
    # odd instances: held out draw 0, all four options tie at 0 on the rest (0.25); held out 1..3, no-fix
    # is chosen on the rest and fails: 0.25 / 4
    assert c["C_f+no-fix"]["ceiling_lodo"] == pytest.approx(0.5 + 0.5 * 0.25 / 4)
    assert sm["over_draws"]["oracle+no-fix"]["Object"]["rate"] == pytest.approx(0.5 + 0.5 * 0.25)
    md = (tmp_path / "leaderboard.md").read_text()
    assert "## Over 4 draws" in md and "Learnable ceiling" in md and "test (none)" in md


def test_label_ceiling_per_suite_and_contexts_from_the_start_stacked_by_source():
    from b2ff_policy.selector.ceiling import context_tables, suite_ceilings

    def sample(inst, draw_labels, no_fix, draw=-1, source=None):
        a = {"suite": "Goal", "instance": inst, "draw": draw, "source_instance": source or inst}
        dl = np.asarray(draw_labels, bool)
        return {
            "attrs": a,
            "labels": dl[0],
            "draw_labels": dl,
            "no_fix_draws": np.asarray(no_fix, bool),
            "candidate_offsets": np.array([-1, 0, 1, 2, 4]),
        }

    whole = sample("g-0", [[0, 1, 0, 0, 0], [0, 1, 0, 0, 1], [0, 1, 0, 0, 0]], [1, 0, 0])
    parts = [sample(f"g-1@draw{j}", [[j == 0, 1, 0, 0, 0]], [0], draw=j, source="g-1") for j in range(3)]
    lone = sample("g-2", [[1, 0, 0, 0, 0]], [0])  # one draw so far (a run in progress): left out
    tables = context_tables([whole, *parts, lone])
    assert [t["instance"] for t in tables] == ["g-0", "g-2", "g-1"] and tables[2]["cand"].shape == (3, 5)
    r = suite_ceilings(tables)["Goal"]
    assert r["contexts"] == 2 and r["draws"] == 3 and r["offsets"][0] == 1.0  # keyed by Delta
    assert r["offsets"][-1] == pytest.approx(1 / 6) and r["offsets"][4] == pytest.approx(1 / 6)
    assert r["no_fix"] == pytest.approx((1 / 3 + 0) / 2)
    assert r["C_f"]["ceiling_lodo"] == 1.0 and r["C_f"]["oracle_draw0"] == 1.0
    assert r["C_f+no-fix"]["flip_share"] == pytest.approx(3 / 12)  # g-0: Δ=+4, no-fix; g-1: Δ=-1
