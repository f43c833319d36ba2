"""The selector (paper App. C) and its losses (App. D) on tiny hand-checked examples: shapes and masking
(a padded slot is never chosen, whatever it holds), each loss against its formula."""

from __future__ import annotations

import dataclasses
import json
import math

import pytest

torch = pytest.importorskip("torch")

from b2ff_policy.selector.losses import (  # noqa: E402
    actor_loss,
    bce_loss,
    critic_loss,
    group_kind,
    group_loss,
    group_weights,
    warm_start_loss,
)
from b2ff_policy.selector.model import NEG, Selector, SelectorConfig, count_parameters  # noqa: E402

D = 12


def _batch(b=3, h=4, c=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    hv = torch.ones(b, h, dtype=torch.bool)
    hv[0, :2] = False  # an early recovery context: two history frames only
    cv = torch.ones(b, c, dtype=torch.bool)
    cv[1, 3:] = False  # a short C_f near the start of the bank
    off = torch.arange(c).expand(b, c).masked_fill(~cv, -1)  # offset positions in Delta, -1: padded
    return {
        "offset_index": off,
        "obs": torch.randn(b, D, generator=g),
        "history": torch.randn(b, h, D, generator=g),
        "history_valid": hv,
        "candidates": torch.randn(b, c, D, generator=g),
        "candidate_valid": cv,
    }


def _model(**kw):
    torch.manual_seed(0)
    return Selector(SelectorConfig(input_dims=(("Object", D), ("Goal", 7)), **kw)).eval()


def test_shapes_and_a_padded_slot_is_never_chosen_whatever_it_holds():
    m, batch = _model(), _batch()
    with torch.no_grad():
        out = m("Object", batch)
    assert out["scores"].shape == out["q1"].shape == out["q2"].shape == (3, 5)
    assert bool((out["scores"][1, 3:] == NEG).all()) and bool(torch.isfinite(out["scores"][1, :3]).all())
    for junk in (1e6, float("inf"), float("nan")):
        b2 = {**batch, "candidates": batch["candidates"].clone(), "history": batch["history"].clone()}
        b2["candidates"][1, 3:] = junk
        b2["history"][0, :2] = junk
        with torch.no_grad():
            s = m("Object", b2)["scores"]
        assert torch.equal(s, out["scores"])  # padded slots reach no valid slot
        assert int(s[1].argmax()) < 3
    with pytest.raises(ValueError, match="no input layer for suite 'Long'"):
        m("Long", batch)


def test_the_paper_size_is_about_six_million_parameters():
    n = count_parameters(Selector(SelectorConfig(input_dims=(("Object", 95),))))
    assert 5.5e6 < n < 6.5e6


def test_an_offset_embedding_needs_the_offsets():
    m, batch = _model(offset_embedding=True), _batch()
    with pytest.raises(ValueError, match="offset_index"):
        m("Object", {k: v for k, v in batch.items() if k != "offset_index"})
    out = m("Object", batch)
    assert torch.allclose(out["scores"], _model(offset_embedding=False)("Object", batch)["scores"])  # zero-init


S = torch.tensor([[1.0, 2.0, 0.5, 9.0], [0.3, -0.2, 0.0, 0.0]])
Y = torch.tensor([[1, 0, 1, 1], [0, 0, 0, 0]])
V = torch.tensor([[True, True, True, False], [True, True, False, False]])


def test_bce_averages_over_each_groups_valid_slots():
    def b(s, y):
        p = 1 / (1 + math.exp(-s))
        return -(y * math.log(p) + (1 - y) * math.log(1 - p))

    g0 = (b(1.0, 1) + b(2.0, 0) + b(0.5, 1)) / 3
    g1 = (b(0.3, 0) + b(-0.2, 0)) / 2
    assert float(bce_loss(S, Y, V)) == pytest.approx((g0 + g1) / 2, rel=1e-6)


def test_the_grouped_loss_equals_its_formula_and_skips_all_fail_groups():
    want = -(1.0 + 0.5) / 2 + math.log(math.exp(1.0) + math.exp(2.0) + math.exp(0.5))  # group 0 only
    assert float(group_loss(S, Y, V)) == pytest.approx(want, rel=1e-6)
    assert float(group_loss(S[1:], Y[1:], V[1:])) == 0.0  # an all-fail batch: no grouped term
    assert float(warm_start_loss(S, Y, V)) == pytest.approx(float(bce_loss(S, Y, V)) + want, rel=1e-6)


def test_group_weights_mark_hard_mixed_groups():
    off = torch.tensor([[-1, 0, 1, 2, 4]] * 4)
    v = torch.ones(4, 5, dtype=torch.bool)
    y = torch.tensor([[0, 0, 0, 1, 0], [1, 0, 0, 0, 0], [1, 1, 1, 1, 1], [0, 0, 0, 0, 0]])
    assert group_kind(y, v, off) == ["hard-mixed", "mixed", "all-success", "all-fail"]
    assert group_weights(y, v, off).tolist() == [1.5, 1.0, 0.5, 0.5]
    v2 = v.clone()
    v2[0, 3] = False  # the only success is a padded slot: the group is all-fail
    assert group_kind(y, v2, off)[0] == "all-fail"


def test_critic_and_actor_losses_against_hand_computation():
    q1 = torch.tensor([[0.2, 0.9, 1.8, 0.0]])
    q2 = torch.tensor([[0.1, 1.0, 0.5, 0.0]])
    y, v, w = Y[:1], V[:1], torch.tensor([1.5])

    def hub(d):
        return 0.5 * d * d if abs(d) <= 1 else abs(d) - 0.5

    per = sum(hub(a - t) + hub(b - t) for a, b, t in ((0.2, 0.1, 1), (0.9, 1.0, 0), (1.8, 0.5, 1)))
    assert float(critic_loss(q1, q2, y, v, w)) == pytest.approx(1.5 * per / 3, rel=1e-6)
    s = S[:1]
    z = [math.exp(x) for x in (1.0, 2.0, 0.5)]
    pi = [x / sum(z) for x in z]
    qmin = (0.1, 0.9, 0.5)
    want = 1.5 * sum(p * (0.05 * math.log(p) - q) for p, q in zip(pi, qmin, strict=True))
    assert float(actor_loss(s, q1, q2, v, w, 0.05)) == pytest.approx(want, rel=1e-6)


def _fake_labels(path, n=24, d=D, suite="Object", seed=0, sha="abc", draws=1):
    """A collect-labels file of ``n`` synthetic groups whose successful candidate is the one nearest o_f;
    with ``draws`` K > 1, draws 1.. of every candidate and of no-fix are coin flips (soft labels)."""
    import numpy as np

    from b2ff_policy.oracle_data import write_sample

    rng = np.random.default_rng(seed)
    for i in range(n):
        c = 5 if i % 4 else 3
        obs = rng.normal(size=d).astype(np.float32)
        cands = rng.normal(size=(c, d)).astype(np.float32)
        j = int(rng.integers(c))
        cands[j] = obs + 0.1 * rng.normal(size=d).astype(np.float32)
        labels = np.zeros(c, bool)
        labels[j] = i % 5 != 0  # every fifth group all-fail
        arrays = {
            "labels": labels,
            "candidate_offsets": np.array([-1, 0, 1, 2, 4][:c]),
            "candidate_encodings": cands,
            "obs_encoding": obs,
            "history_encodings": rng.normal(size=(2 + i % 3, d)).astype(np.float32),
        }
        if draws > 1:
            extra = np.random.default_rng(1000 + i).random((draws - 1, c + 1)) < 0.5
            arrays["draw_labels"] = np.concatenate([labels[None], extra[:, :c]])
            arrays["no_fix_draws"] = np.concatenate([[i % 3 == 0], extra[:, c]])
            arrays["draws"] = np.arange(draws)
        attrs = {"instance": f"inst-{i:03d}", "suite": suite, "type": "object_xy", "bin": 1, "policy_sha": sha}
        write_sample(path, f"inst-{i:03d}", 0, arrays, {**attrs, "no_fix_success": bool(i % 3 == 0), "draw": -1})


def test_data_split_is_by_instance_and_collate_pads_right_aligned_history(tmp_path):
    from b2ff_policy.selector.data import collate, load_groups, split_by_instance

    _fake_labels(tmp_path / "oracle_Object_train.hdf5")
    groups = load_groups([tmp_path / "oracle_Object_train.hdf5"])
    assert len(groups) == 24 and {g.kind for g in groups} == {"all-fail", "mixed"}
    tr, va = split_by_instance(groups, 0.25, seed=0)
    assert {g.instance for g in tr}.isdisjoint({g.instance for g in va}) and len(tr) + len(va) == 24 and va
    assert split_by_instance(list(reversed(groups)), 0.25, seed=0)[1] == list(reversed(va))  # order-free
    b = collate(groups[:4])
    assert b["history"].shape == (4, 4, D) and b["candidates"].shape == (4, 5, D)
    g0 = groups[0]
    assert b["history_valid"][0].tolist() == [False] * (4 - len(g0.history)) + [True] * len(g0.history)
    assert b["candidate_valid"][0].tolist() == [True, True, True, False, False]  # group 0 has 3 candidates
    with pytest.raises(ValueError, match="one suite"):
        collate([g0, dataclasses.replace(g0, suite="Goal")])


def test_groups_carry_rates_over_draws_and_format_1_files_load_as_one_draw(tmp_path):
    import h5py
    import numpy as np

    from b2ff_policy.oracle_data import load_oracle_dataset
    from b2ff_policy.selector.data import load_groups

    _fake_labels(tmp_path / "k4.hdf5", n=6, draws=4)
    raw = load_oracle_dataset(tmp_path / "k4.hdf5")
    for g, r in zip(load_groups([tmp_path / "k4.hdf5"]), raw, strict=True):
        assert g.draws == 4 and g.labels.tolist() == r["draw_labels"][0].tolist()  # labels: draw 0
        np.testing.assert_allclose(g.rates, r["draw_labels"].mean(axis=0))
        assert g.no_fix_rate == pytest.approx(r["no_fix_draws"].mean())
    _fake_labels(tmp_path / "v1.hdf5", n=3)
    with h5py.File(tmp_path / "v1.hdf5", "a") as f:  # as a file of the format before draws
        f.attrs["format"] = "b2ff-oracle-dataset/1"
        for name in f:
            del f[name].attrs["draw"]
    old = load_oracle_dataset(tmp_path / "v1.hdf5")
    assert all(x["draw_labels"].shape == (1, len(x["labels"])) and x["draws"].tolist() == [0] for x in old)
    g = load_groups([tmp_path / "v1.hdf5"])[0]
    assert g.draws == 1 and g.rates.tolist() == g.labels.astype(float).tolist()
    assert g.no_fix_rate == float(g.no_fix_success)
    with h5py.File(tmp_path / "v9.hdf5", "w") as f:
        f.attrs["format"] = "b2ff-oracle-dataset/9"
    with pytest.raises(ValueError, match="another b2ff version"):
        load_oracle_dataset(tmp_path / "v9.hdf5")


def test_training_reads_the_rates_and_draw_zero_when_asked(tmp_path):
    """Soft labels (issue 26): a K = 4 file trains on the rates, not the bits of its draw-0 file; with
    ``soft_labels`` off it trains the same bits as the file of draw 0 alone; a K = 1 file is the same
    either way (its rates are its labels)."""
    from b2ff_policy.selector.train import SelectorTrainConfig, train_selector

    _fake_labels(tmp_path / "one" / "oracle_Object_train.hdf5")
    _fake_labels(tmp_path / "four" / "oracle_Object_train.hdf5", draws=4)
    small = SelectorConfig(input_dims=(), width=32, step_hidden=32, heads=4, latents=4)
    cfg = SelectorTrainConfig(
        labels=(tmp_path / "one",), model=small, preset="debug", seeds=(0,), out=tmp_path / "a", proxy_init=False
    )

    def weights(name, **kw):
        return (train_selector(dataclasses.replace(cfg, out=tmp_path / name, **kw)) / "model.safetensors").read_bytes()

    one = weights("a")
    assert weights("b", labels=(tmp_path / "four",), soft_labels=False) == one
    assert weights("c", labels=(tmp_path / "four",)) != one
    assert weights("d", soft_labels=False) == one


def test_seeded_training_is_bitwise_reproducible_and_the_checkpoint_round_trips(tmp_path):
    from b2ff_policy.selector.data import collate, load_groups
    from b2ff_policy.selector.train import SelectorTrainConfig, load_selector, train_selector

    _fake_labels(tmp_path / "labels" / "oracle_Object_train.hdf5")
    small = SelectorConfig(input_dims=(), width=32, step_hidden=32, heads=4, latents=4)
    cfg = SelectorTrainConfig(
        labels=(tmp_path / "labels",), model=small, preset="debug", seeds=(0, 1), out=tmp_path / "a", proxy_init=False
    )
    a = train_selector(cfg)
    b = train_selector(dataclasses.replace(cfg, out=tmp_path / "b"))
    assert (a / "model.safetensors").read_bytes() == (b / "model.safetensors").read_bytes()
    meta = json.loads((a / "config.json").read_text())
    assert meta["model"]["input_dims"] == [["Object", D]] and meta["lineage"]["policy_sha"] == {"Object": ["abc"]}
    assert len(meta["seeds"]) == 2 and len(meta["seeds"][0]["epochs"]["fine"]) == 2
    model, meta2 = load_selector(a)
    assert meta2 == meta
    batch = collate(load_groups([tmp_path / "labels" / "oracle_Object_train.hdf5"])[:3])
    with torch.no_grad():
        again = load_selector(a)[0]("Object", batch)["scores"]
        assert torch.equal(model("Object", batch)["scores"], again)
    with pytest.raises(ValueError, match="train groups only"):
        _fake_labels(tmp_path / "oracle_Object_test.hdf5", n=2)
        train_selector(dataclasses.replace(cfg, labels=(tmp_path / "oracle_Object_test.hdf5",)))


SMALL = SelectorConfig(input_dims=(), width=32, step_hidden=32, heads=4, latents=4)


def _trained(tmp_path, suite="Fake", d=4, sha=None):
    from fake_policies import DeterministicFake

    from b2ff_policy.policies import fingerprint
    from b2ff_policy.selector.train import SelectorTrainConfig, train_selector

    sha = sha or fingerprint(DeterministicFake())["sha"]
    _fake_labels(tmp_path / "labels" / f"oracle_{suite}_train.hdf5", d=d, suite=suite, sha=sha)
    cfg = SelectorTrainConfig(
        labels=(tmp_path / "labels",), model=SMALL, preset="debug", seeds=(0,), out=tmp_path / "sel", proxy_init=False
    )
    return train_selector(cfg)


def test_the_b2ff_rule_on_the_fake_env_picks_its_top_score_and_shares_the_oracles_branch(tmp_path):
    from fake_policies import DeterministicFake, FakeInjectEnv, fake_instance

    from b2ff_policy.harness import EvalConfig, run_instance

    sel = _trained(tmp_path)
    cfg = EvalConfig(rules=("no-fix", "b2ff", "oracle"), selector=str(sel))
    rows = {
        r["rule"]: r
        for r in run_instance(FakeInjectEnv(horizon=100, goal=0.8), DeterministicFake(), fake_instance(), cfg)
    }
    b, o = rows["b2ff"], rows["oracle"]
    assert b["scores"] is not None and len(b["scores"]) == len(b["candidate_indices"]) == len(o["labels"])
    pos = b["candidate_indices"].index(b["chosen_index"])
    assert pos == max(range(len(b["scores"])), key=lambda i: b["scores"][i])
    assert b["success"] == o["labels"][pos]  # holding its choice is that candidate's labelled branch
    assert b["select_seconds"] is not None


def test_a_mismatched_selector_is_a_clear_error_before_any_episode(tmp_path):
    from fake_policies import DeterministicFake, FakeInjectEnv, fake_instance

    from b2ff_policy.harness import EvalConfig, run_instance
    from b2ff_policy.rules import make_rule

    env, pol, inst = FakeInjectEnv(), DeterministicFake(), fake_instance()
    with pytest.raises(ValueError, match="no selector at"):
        run_instance(env, pol, inst, EvalConfig(rules=("b2ff",), selector=str(tmp_path / "none")))
    other_suite = _trained(tmp_path / "a", suite="Goal")
    with pytest.raises(ValueError, match="no input layer for suite 'Fake'"):
        make_rule("b2ff", policy=pol, suite="Fake", selector=other_suite)
    other_dim = _trained(tmp_path / "b", d=6)
    with pytest.raises(ValueError, match="reads 6-d features on Fake; the policy encodes 4"):
        make_rule("b2ff", policy=pol, suite="Fake", selector=other_dim)
    other_policy = _trained(tmp_path / "c", sha="0123456789abcdef")
    with pytest.raises(ValueError, match=r"made for policy \(version 0123456789abcdef\) on Fake, not for this one"):
        run_instance(env, pol, inst, EvalConfig(rules=("no-fix", "b2ff"), selector=str(other_policy)))


def _trajs(n=12, d=D, seed=0):
    import numpy as np

    from b2ff_policy.selector.proxy import Trajectory

    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        T = 40 if i % 4 == 0 else 180  # every fourth too short for a negative (> 10 chunks = 100 steps)
        drift = np.linspace(0, 3, T)[:, None] * rng.normal(size=d)  # progress along a direction
        out.append(
            Trajectory(
                "Object", f"Object/demos/demo_{i:02d}", (drift + 0.05 * rng.normal(size=(T, d))).astype(np.float32)
            )
        )
    return out


def test_stage1_pairs_obey_the_buckets_and_never_cross_trajectories_or_splits():
    import numpy as np

    from b2ff_policy.selector.proxy import ProxyConfig, chunk_gap, gap_bucket, sample, split_trajectories

    assert gap_bucket(np.array([1, 2, 3, 4, 5, 8, 9, 16, 17, 40])).tolist() == [0, 0, 1, 1, 2, 2, 3, 3, 4, 4]
    trajs, cfg = _trajs(), ProxyConfig()
    smp = sample(trajs, 2000, cfg, np.random.default_rng(1))
    lens = np.array([len(t.feats) for t in trajs])[smp["traj"]]
    gap = chunk_gap(smp["a"], smp["b"], 10)
    assert (gap >= 1).all() and (gap_bucket(gap) == smp["bucket"]).all()  # no gap-0 pair; buckets exact
    assert ((smp["b"] < lens) & (smp["p"] < lens) & (smp["n"] < lens)).all()  # indices of the same trajectory
    assert (np.abs(smp["p"] - smp["a"]) <= 10).all() and (smp["p"] != smp["a"]).all()
    neg = smp["has_neg"]
    assert (np.abs(smp["n"][neg] - smp["a"][neg]) > 100).all() and not neg[lens == 40].any()
    assert set(np.unique(smp["bucket"])) == {0, 1, 2, 3, 4}  # stratified: long gaps are drawn too
    tr, va, te = split_trajectories(trajs)
    keys = [{t.key for t in x} for x in (tr, va, te)]
    assert sum(map(len, keys)) == len(trajs) and not (keys[0] & keys[1] or keys[0] & keys[2] or keys[1] & keys[2])


def test_stage1_trains_the_projectors_and_reports_its_accuracies():
    from b2ff_policy.selector.model import Selector
    from b2ff_policy.selector.proxy import ProxyConfig, train_proxy

    torch.manual_seed(0)
    m = Selector(dataclasses.replace(SMALL, input_dims=(("Object", D),)))
    before = m.step_in["Object"][1].weight.clone()
    res = train_proxy(m, _trajs(n=30), ProxyConfig(epochs=3, anchors_per_epoch=256, batch=64), seed=0)
    assert not torch.equal(before, m.step_in["Object"][1].weight)
    assert len(res["epochs"]) == 3 and {"gap_acc", "rank_acc"} <= set(res["test"]) and sum(res["trajectories"]) == 30
    assert res["test"]["rank_acc"] > 0.5  # progress along a direction: near is nearer than far


@pytest.mark.slow
@pytest.mark.ci_slow
def test_the_shipped_selector_on_a_real_board_and_offline_equals_online(tmp_path):
    """A real leaderboard with b2ff and b2ff-abstain (shipped selectors, found by the policy's
    fingerprint); with branching off each runs its own episode from reset, and scoring it offline from
    the oracle's labels gives the same success on every instance (an abstention: the no-fix row's)."""
    import json

    from b2ff_policy.harness import EvalConfig
    from b2ff_policy.leaderboard import LeaderboardConfig, run_leaderboard
    from b2ff_policy.selector.evaluate import offline_rows
    from b2ff_policy.selector.rule import SHIPPED, SHIPPED_ABSTAIN

    ev = EvalConfig(rules=("no-fix", "b2ff", "b2ff-abstain", "oracle"), branching="off")
    sm = run_leaderboard(LeaderboardConfig(suites=("Object",), n=3, eval=ev, workers=1, qualitative=0, out=tmp_path))
    assert sm["missing_rows"] == 0 and {"b2ff", "b2ff-abstain"} <= set(sm["rules"])
    rows = [json.loads(x) for x in (tmp_path / "episodes.jsonl").read_text().splitlines()]
    for rule, path in (("b2ff", SHIPPED), ("b2ff-abstain", SHIPPED_ABSTAIN)):
        online = {r["instance"]: r for r in rows if r["rule"] == rule}
        assert all(not r["branched"] for r in online.values())  # independent episodes
        offline = {r["instance"]: r for r in offline_rows(path, tmp_path, rule=rule)}
        assert set(offline) == set(online) and len(online) == 3
        for i, r in online.items():
            assert offline[i]["success"] == r["success"], (rule, i)
            if offline[i]["context"]:
                assert r["chosen_offset"] == offline[i]["chosen_offset"], (rule, i)
                assert bool(r["abstained"]) == offline[i]["abstained"], (rule, i)
