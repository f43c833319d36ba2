"""Expert-takeover demos (``b2ff collect-takeovers``): real policy rollout, expert finishes, resumable file."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

pytest.importorskip("torch")

from b2ff_policy.reference.data import DemoArrays, concat_demos  # noqa: E402
from b2ff_policy.reference.train import suite_layout  # noqa: E402


def _arrays(n_rows: list[int], task: int, placements: str) -> DemoArrays:
    x, start, end, row = [], [], [], 0
    for n in n_rows:
        x.append(np.full((n, 3), float(row), np.float32))
        start += [row] * n
        end += [row + n] * n
        row += n
    return DemoArrays(
        x=np.concatenate(x),
        actions=np.zeros((row, 7), np.float32),
        task=np.full(row, task),
        start=np.array(start),
        end=np.array(end),
        instructions={task: f"task {task}"},
        n_demos=len(n_rows),
        placements=placements,
    )


def test_concat_demos_keeps_every_sample_inside_its_own_demo():
    a, b = _arrays([5, 3], 0, "sampled"), _arrays([4], 1, "takeover")
    c = concat_demos([a, b])
    assert c.n_demos == 3 and len(c.x) == 12 and c.placements == "sampled+takeover"
    assert c.start[8] == 8 and c.end[8] == 12 and c.end[0] == 5  # b's rows re-offset past a's
    batch = c.sample(np.random.default_rng(0), 256, chunk=4, max_k=3)
    # a sample's future rows come from its own demo: the feature value there is the demo's first row
    assert np.array_equal(batch["next"][:, 0], batch["x"][:, 0]) and np.array_equal(batch["goal"], batch["x"])
    # shares: the expected batch share of each part, whatever its number of rows
    w = concat_demos([a, b], shares=[0.25, 0.75]).sample(np.random.default_rng(0), 4000, chunk=4, max_k=1)
    assert 0.72 < np.mean(w["task"] == 1) < 0.78
    with pytest.raises(ValueError, match="summing to 1"):
        concat_demos([a, b], shares=[0.5, 0.6])
    with pytest.raises(ValueError, match="two instructions"):
        concat_demos([b, dataclasses.replace(b, instructions={1: "other"})])


def test_takeover_from_a_policy_state_is_a_demo_the_trainer_reads(tmp_path):
    """One real Object rollout of the shipped policy; the expert takes over mid-episode and finishes."""
    from b2ff_policy.reference.data import load_suite_demos
    from b2ff_policy.reference.takeovers import TakeoverConfig, collect_takeovers

    cfg = TakeoverConfig(
        suite="Object", tasks=(2,), rollouts=1, takeovers=1, from_successes=True, workers=1, out=tmp_path
    )
    path = collect_takeovers(cfg)
    (summary_file,) = (tmp_path / "shards" / "Object").glob("rollout_*.json")
    summary = json.loads(summary_file.read_text())
    (tk,) = summary["takeovers"]
    assert tk["decision_point"] >= 1 and tk["success"], summary  # the expert finishes from a policy state
    spec, counts, _ = suite_layout("Object")
    data = load_suite_demos(path, spec, counts)
    assert data.n_demos == 1 and len(data.x) == tk["steps"] and data.placements == "takeover"
    import h5py

    with h5py.File(path, "r") as f:
        (g,) = f["data"].values()
        assert g.attrs["takeover_step"] == tk["start_step"] > 0
        states = g["states"][()]
        # the demo starts where the policy left the scene: sim time already runs, the arm moved away
        assert states[0][0] > 0 and not np.allclose(g["obs/state"][0][:3], g["obs/state"][-1][:3])
        assert np.abs(g["actions"][()]).max() <= 1.0
    stamp = summary_file.stat().st_mtime_ns
    assert load_suite_demos(collect_takeovers(cfg), spec, counts).n_demos == 1  # resume: nothing redone
    assert summary_file.stat().st_mtime_ns == stamp
    with pytest.raises(ValueError, match="another checkpoint"):
        collect_takeovers(
            TakeoverConfig(
                suite="Object", checkpoint=tmp_path / "other", tasks=(2,), rollouts=1, workers=1, out=tmp_path
            )
        )


def test_train_policy_reads_extra_demo_dirs(tmp_path):
    from test_reference import _fake_suite_file

    from b2ff_policy.reference.train import TrainConfig, train_policy

    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    _fake_suite_file(tmp_path / "a" / "Object.hdf5", demos=3)
    _fake_suite_file(tmp_path / "b" / "Object.hdf5", demos=2)
    cfg = TrainConfig(suite="Object", preset="debug", demos=tmp_path / "a", extra_demos=(tmp_path / "b",))
    out = train_policy(dataclasses.replace(cfg, out=tmp_path / "ckpt"))
    meta = json.loads((out / "config.json").read_text())
    assert meta["data"]["demos"] == 6 + 4 and meta["train"]["extra_demos"] == [str(tmp_path / "b")]
    shared = train_policy(dataclasses.replace(cfg, extra_share=0.5, out=tmp_path / "c1"))
    assert json.loads((shared / "config.json").read_text())["train"]["extra_share"] == 0.5
    with pytest.raises(ValueError, match="needs extra_demos"):
        train_policy(dataclasses.replace(cfg, extra_demos=(), extra_share=0.5))
    with pytest.raises(FileNotFoundError, match="collect-demos"):
        train_policy(dataclasses.replace(cfg, extra_demos=(tmp_path / "missing",), out=tmp_path / "c2"))


def test_dagger_rounds_chain_train_and_takeovers_and_resume(tmp_path, capsys):
    """`b2ff dagger`: round 0 trains on the demos, round 1 collects takeovers with round 0's policy on a
    real env and trains on both; a rerun redoes nothing; other settings in the same dir are refused."""
    from test_reference import _fake_suite_file

    from b2ff_policy.reference.dagger import DaggerConfig, run_dagger
    from b2ff_policy.reference.policy import checkpoint_fingerprint
    from b2ff_policy.reference.train import TrainConfig

    (tmp_path / "demos").mkdir()
    _fake_suite_file(tmp_path / "demos" / "Object.hdf5", demos=2)
    cfg = DaggerConfig(
        suite="Object",
        rounds=1,
        tasks=("1",),
        rollouts=(1,),
        takeovers=3,
        expert_extra_steps=300,
        extra_share=(0.5,),
        workers=1,
        out=tmp_path / "dagger",
        train=TrainConfig(demos=tmp_path / "demos", preset="debug"),
    )
    final = run_dagger(cfg)
    root = tmp_path / "dagger" / "Object"
    assert final == root / "round_1" / "policy"
    (side,) = (root / "round_1" / "takeovers" / "shards" / "Object").glob("rollout_*.json")
    summary = json.loads(side.read_text())
    # the debug policy (2 optimiser steps on synthetic demos) fails; the expert took over from its state
    assert not summary["policy_success"] and any(t["success"] for t in summary["takeovers"]), summary
    n_tk = sum(t["success"] for t in summary["takeovers"])
    assert summary["checkpoint"] == str(root / "round_0" / "policy")
    assert summary["checkpoint_sha"] == checkpoint_fingerprint(root / "round_0" / "policy")
    meta = json.loads((final / "config.json").read_text())
    assert meta["train"]["extra_share"] == 0.5 and meta["data"]["demos"] == 4 + n_tk
    src = meta["data"]["sources"]
    assert [s["placements"] for s in src] == ["init-states", "takeover"]
    assert src[1]["checkpoint_sha"] == summary["checkpoint_sha"] and src[1]["demos"] == n_tk
    stamps = {
        p: p.stat().st_mtime_ns
        for p in (side, final / "model.safetensors", root / "round_0" / "policy" / "config.json")
    }
    capsys.readouterr()
    assert run_dagger(cfg) == final  # resume: every round is found done
    assert "trained already" in capsys.readouterr().out
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    with pytest.raises(ValueError, match="other settings"):
        run_dagger(dataclasses.replace(cfg, extra_share=(0.25,)))
    with pytest.raises(ValueError, match="other settings"):  # the action-head settings reach every round
        run_dagger(dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, hindsight_k=3)))
    with pytest.raises(ValueError, match="comma-separated"):
        run_dagger(dataclasses.replace(cfg, rounds=2, tasks=("1", "x")))
    with pytest.raises(ValueError, match="per round"):  # the rounds set these themselves
        run_dagger(dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, extra_share=0.1)))
    with pytest.raises(ValueError, match="set --suite only"):
        run_dagger(dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, suite="Goal")))


@pytest.mark.parametrize("failed", [0, 2])
def test_dagger_round_without_takeover_demos_stops_or_says_why(tmp_path, monkeypatch, failed):
    """No takeover demo in a round: a policy that solved every rollout is the result; one whose failures
    the expert could not finish is a clear error, not a silent retrain on nothing new."""
    import h5py
    from test_reference import _fake_suite_file

    from b2ff_policy.reference import dagger
    from b2ff_policy.reference.train import TrainConfig, train_policy

    _fake_suite_file(tmp_path / "Object.hdf5", demos=2)
    start = train_policy(TrainConfig(suite="Object", preset="debug", demos=tmp_path, out=tmp_path / "start"))

    def no_demos(cfg):
        cfg.out.mkdir(parents=True)
        with h5py.File(cfg.out / "Object.hdf5", "w") as f:
            f.create_group("data").attrs.update(n_demos=0, per_task=json.dumps({"1": {"policy_failed": failed}}))
        return cfg.out / "Object.hdf5"

    monkeypatch.setattr(dagger, "collect_takeovers", no_demos)
    train = TrainConfig(demos=tmp_path, preset="debug")
    cfg = dagger.DaggerConfig(suite="Object", start=start, rounds=2, out=tmp_path / "d", train=train)
    if failed:
        with pytest.raises(RuntimeError, match="finished none of its takeovers from 2 failed rollouts"):
            dagger.run_dagger(cfg)
    else:
        assert dagger.run_dagger(cfg) == start.absolute()
    assert not (tmp_path / "d" / "Object" / "round_1" / "policy").exists()
