"""``selector.nested``: the deployable gain by nested grouped CV scores only init states the selection never saw."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("torch")

from b2ff_policy.selector import nested  # noqa: E402
from b2ff_policy.selector.data import Group  # noqa: E402

D = 4
LINEAR = ("constant", "logistic(l2=1)")


def _groups(n: int, signal: bool, seed: int = 0) -> list[Group]:
    """n init states of one suite, each one context over 4 draws. With ``signal``, offset 0 succeeds
    where the recovery entry f is early and offset +1 where it is late (the logistic selector reads
    offset x f); without it, which one succeeds is a coin per context. No-fix succeeds one draw in four."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        obs = rng.normal(size=D).astype(np.float32)
        early = bool(rng.integers(0, 2))
        good = (0 if early else 2) if signal else int(rng.integers(0, 2)) * 2
        rates = np.full(5, 0.0)
        rates[1 + good // 2] = 1.0  # offset 0 (index 1) or +1 (index 2)
        outcomes = np.zeros((4, 6))
        outcomes[:, :5] = rates
        outcomes[0, 5] = 1.0  # no-fix: one of four draws
        out.append(
            Group(
                suite="Fake",
                instance=f"i{i:03d}",
                type="object_xy" if i % 2 else "gripper_xy",
                bin=0,
                obs=obs,
                history=np.stack([obs, obs]),
                candidates=np.tile(obs, (5, 1)) * np.arange(1, 6)[:, None],
                labels=rates > 0.5,
                offsets=np.array([-1, 0, 1, 2, 4]),
                no_fix_success=True,
                policy_sha="abc",
                rates=rates,
                no_fix_rate=0.25,
                draws=4,
                task_id=i % 3,
                init_state=i,
                f=2 if early else 8,
                outcomes=outcomes,
            )
        )
    return out


def _run(monkeypatch, tmp_path, groups, **kw):
    monkeypatch.setattr(nested, "load_all", lambda paths: list(groups) if paths else [])
    cfg = nested.GainConfig(labels=(tmp_path / "x",), learners=LINEAR, resamples=500, out=tmp_path / "out", **kw)
    return nested.deployable_gain(cfg, progress=lambda m: None)


def test_every_context_is_scored_once_in_the_fold_of_its_init_state(monkeypatch, tmp_path):
    groups = _groups(60, signal=True)
    sm = _run(monkeypatch, tmp_path, groups)
    rows = sm["rows"]
    assert sorted(r["instance"] for r in rows) == sorted(g.instance for g in groups)
    folds: dict[tuple, set] = {}
    for r in rows:
        folds.setdefault(tuple(r["key"]), set()).add(r["outer_fold"])
    assert all(len(v) == 1 for v in folds.values())
    assert len({r["outer_fold"] for r in rows}) == 5
    assert (tmp_path / "out" / "gain.md").exists()
    saved = json.loads((tmp_path / "out" / "gain.json").read_text())
    assert saved["summary"]["all"]["contexts"] == 60
    assert nested.gain_markdown(saved) == (tmp_path / "out" / "gain.md").read_text()  # --done re-reads it


def test_a_learnable_signal_gains_and_a_coin_does_not(monkeypatch, tmp_path):
    s = _run(monkeypatch, tmp_path, _groups(80, signal=True))["summary"]["all"]
    # the logistic selector reads obs[0]: near every context's good option (rate 1) against no-fix's 0.25
    assert s["G_b2ff-abstain"]["mean"] > 0.5 and s["G_b2ff-abstain"]["lo"] > 0.3
    assert s["G_const"]["mean"] < 0.5  # a constant is right about half the time
    coin = _run(monkeypatch, tmp_path, _groups(80, signal=False, seed=1))["summary"]["all"]
    # nothing to learn across init states: no better than the constant, far below the LODO ceiling
    assert coin["G_b2ff-abstain"]["mean"] < 0.5
    assert coin["G_lodo"]["mean"] == pytest.approx(0.75)  # per context the best option is stable over draws
    assert coin["types"]["object_xy"]["offsets"]["-1"] == pytest.approx(-0.25)  # offset -1 never succeeds


def test_a_baseline_pairs_by_instance(monkeypatch, tmp_path):
    groups = _groups(40, signal=True)
    base = {("Fake", g.instance): 0.5 for g in groups[:20]}
    monkeypatch.setattr(nested, "_baseline_no_fix", lambda paths: base)
    s = _run(monkeypatch, tmp_path, groups, baseline=(tmp_path / "b",))["summary"]["all"]
    assert s["G_vs_baseline"]["n_keys"] == 20
