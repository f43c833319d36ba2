"""Issue 26: soft labels, the simple selectors, the floor (a selector below the best constant on the
held-out init states is not shipped) and ``b2ff-abstain`` (C_f + {no-fix}), on hand-made groups and the
fake env."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from b2ff_policy.selector.data import Group  # noqa: E402
from b2ff_policy.selector.linear import LinearConfig, choose, fit_linear, option_features  # noqa: E402
from b2ff_policy.selector.losses import bce_loss, group_kind, group_loss  # noqa: E402

D = 6


def _group(rates, no_fix, *, suite="Object", key=0, draws=4, seed=0, offsets=(-1, 0, 1, 2, 4)):
    rng = np.random.default_rng(seed)
    c = len(rates)
    return Group(
        suite=suite,
        instance=f"i{key}",
        type="",
        bin=0,
        obs=rng.normal(size=D).astype(np.float32),
        history=rng.normal(size=(3, D)).astype(np.float32),
        candidates=rng.normal(size=(c, D)).astype(np.float32),
        labels=np.asarray(rates) > 0.5,
        offsets=np.asarray(offsets[:c], np.int64),
        no_fix_success=no_fix > 0.5,
        policy_sha="abc",
        rates=np.asarray(rates, np.float64),
        no_fix_rate=float(no_fix),
        draws=draws,
        task_id=0,
        init_state=key,
        f=3,
    )


# ---------------------------------------------------------------------- soft labels


def test_soft_label_losses_and_group_kinds_against_hand_computation():
    s = torch.tensor([[1.0, -0.5, 0.2], [0.3, 0.1, -1.0], [2.0, 1.0, 0.0]])
    y = torch.tensor([[0.5, 0.25, 0.0], [0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])
    v = torch.ones(3, 3, dtype=torch.bool)

    def b(z, t):
        p = 1 / (1 + math.exp(-z))
        return -(t * math.log(p) + (1 - t) * math.log(1 - p))

    want = np.mean(
        [np.mean([b(float(z), float(t)) for z, t in zip(sr, yr, strict=True)]) for sr, yr in zip(s, y, strict=True)]
    )
    assert float(bce_loss(s, y, v)) == pytest.approx(want, rel=1e-6)  # BCE on rates
    lse = [math.log(sum(math.exp(float(z)) for z in row)) for row in s]
    g0 = -(0.5 * 1.0 + 0.25 * -0.5) / 0.75 + lse[0]  # the grouped objective on the rates (Y_f = 0.75)
    g2 = -(2.0 + 1.0 + 0.0) / 3.0 + lse[2]
    assert float(group_loss(s, y, v)) == pytest.approx((g0 + g2) / 2, rel=1e-6)  # all-fail group 1 left out
    off = torch.tensor([[-1, 0, 1], [-1, 0, 1], [-1, 0, 1]])
    assert group_kind(y, v, off) == ["mixed", "all-fail", "all-success"]
    # a success sometimes, but never at -1, 0, +1: hard-mixed; rates of 0.75 everywhere: mixed, not all-success
    y2 = torch.tensor([[0.0, 0.0, 0.0, 0.25, 0.0], [0.75, 0.75, 0.75, 0.75, 0.75]])
    assert group_kind(y2, torch.ones(2, 5, dtype=torch.bool), torch.tensor([[-1, 0, 1, 2, 4]] * 2)) == [
        "hard-mixed",
        "mixed",
    ]
    assert _group([0.75] * 5, 0.5).kind == "mixed" and _group([1.0] * 5, 0.0).kind == "all-success"
    assert _group([0.0] * 5, 1.0).kind == "all-fail"  # kinds of C_f, on rates (labels.bool() would say mixed)


def test_training_targets_are_rates_and_validation_is_expected_success():
    from b2ff_policy.selector.data import collate
    from b2ff_policy.selector.train import top1

    gs = [_group([0.25, 0.5, 0.0, 1.0, 0.75], 0.5, key=k, seed=k) for k in range(3)]
    b = collate(gs, soft=True, abstain=True)
    assert b["labels"][0].tolist() == [0.25, 0.5, 0.0, 1.0, 0.75, 0.5] and b["candidate_valid"].all()
    assert collate(gs)["labels"][0].tolist() == [0.0, 0.0, 0.0, 1.0, 1.0]  # draw 0's labels (rate > 0.5 here)

    class Picks:  # a model that always scores slot 1 highest
        def eval(self):
            return self

        def __call__(self, suite, batch):
            s = torch.zeros(batch["candidates"].shape[:2])
            s[:, 1] = 1.0
            return {"scores": s}

    assert top1(Picks(), gs) == pytest.approx(0.5)  # the rate of the chosen slot, not one draw


# ---------------------------------------------------------------------- simple selectors


def test_a_logistic_model_learns_what_a_constant_cannot_and_round_trips(tmp_path):
    """Success goes to C_f's candidate nearest o_f (cosine), wherever it sits: the logistic model on the
    geometry features finds it, the best constant per suite cannot."""
    from b2ff_policy.selector.cv import evaluate
    from b2ff_policy.selector.linear import LinearSelector

    rng = np.random.default_rng(0)
    groups = []
    for k in range(60):
        g = _group([0.0] * 5, 0.2, key=k, seed=k)
        j = int(rng.integers(5))
        g.candidates[j] = g.obs + 0.05 * rng.normal(size=D)
        rates = np.zeros(5)
        rates[j] = 0.9
        groups.append(dataclasses.replace(g, rates=rates, labels=rates > 0.5))
    train, test = groups[:40], groups[40:]
    logi = fit_linear(LinearConfig("logistic", l2=1.0), train)
    const = fit_linear(LinearConfig("constant"), train)
    el, ec = evaluate(logi, test), evaluate(const, test)
    assert el["b2ff"] > 0.8 and ec["b2ff"] < 0.5 and el["b2ff-abstain"] > 0.8
    assert el["brier"]["Object"] < ec["brier"]["Object"]  # probabilities, scored for calibration
    path = logi.save(tmp_path / "sel")
    assert not list(tmp_path.glob("sel/*.pkl")) and (path / "model.safetensors").exists()
    again = LinearSelector.load(path)
    assert all(np.array_equal(again.scores(g), logi.scores(g)) for g in test)
    assert option_features(test[0], per_suite=False).shape[0] == 6  # C_f's five, then no-fix


def test_abstain_is_never_chosen_when_masked_and_chosen_when_it_alone_succeeds():
    only_nofix = [_group([0.0] * 5, 1.0, key=k, seed=k) for k in range(20)]
    for cfg in (LinearConfig("constant"), LinearConfig("logistic"), LinearConfig("uplift")):
        m = fit_linear(cfg, only_nofix)
        for g in only_nofix:
            s = m.scores(g)
            assert choose(s, abstain=True) == 5, cfg  # C_f + {no-fix}: no-fix alone succeeds
            assert choose(s, abstain=False) < 5, cfg  # masked (b2ff): a candidate, whatever no-fix scores
    never = [_group([0.0, 1.0, 0.0, 0.0, 0.0], 0.0, key=k, seed=k) for k in range(20)]
    m = fit_linear(LinearConfig("logistic"), never)
    assert {choose(m.scores(g), abstain=True) for g in never} == {1}
    # the App. C model's no-fix token: masked it is absent, and a model without it refuses the slot
    from b2ff_policy.selector.data import collate
    from b2ff_policy.selector.model import Selector, SelectorConfig

    cfg = SelectorConfig(input_dims=(("Object", D),), width=32, step_hidden=32, heads=4, latents=4)
    torch.manual_seed(0)
    tok = Selector(dataclasses.replace(cfg, abstain_token=True)).eval()
    with torch.no_grad():
        assert tok("Object", collate(never[:2]))["scores"].shape == (2, 5)
        assert tok("Object", collate(never[:2], abstain=True))["scores"].shape == (2, 6)
        with pytest.raises(ValueError, match="no no-fix token"):
            Selector(cfg).eval()("Object", collate(never[:2], abstain=True))


# ---------------------------------------------------------------------- the floor


class _Cheat:
    """A learner that is perfect on every group but the held-out init states, and worst there."""

    kind = "cheat"

    def __init__(self, held):
        self.held = held

    def fit(self, groups, seed):
        held = self.held

        class S:
            n_params = 1

            def scores(self, g):
                r = g.option_rates()
                return -r if g.key in held else r

            def probs(self, g):
                return None

        return S()


def _floor_labels(tmp_path, d=D, sha="abc"):
    """Label files where offset 0 succeeds half the time, the others never, no-fix a quarter."""
    from b2ff_policy.oracle_data import write_sample

    rng = np.random.default_rng(0)
    for i in range(40):
        draws = np.zeros((4, 5), bool)
        draws[: 2 + i % 2, 1] = True
        arrays = {
            "labels": draws[0],
            "draw_labels": draws,
            "no_fix_draws": np.array([i % 4 == 0, False, False, False]),
            "draws": np.arange(4),
            "candidate_offsets": np.array([-1, 0, 1, 2, 4]),
            "candidate_encodings": rng.normal(size=(5, d)).astype(np.float32),
            "obs_encoding": rng.normal(size=d).astype(np.float32),
            "history_encodings": rng.normal(size=(2, d)).astype(np.float32),
            "f": np.asarray(3),
        }
        attrs = {"instance": f"inst-{i:03d}", "suite": "Fake", "type": "object_xy", "bin": 1, "policy_sha": sha}
        attrs.update(task_id=0, init_state_id=i, no_fix_success=bool(i % 4 == 0), draw=-1)
        write_sample(tmp_path / "labels" / "oracle_Fake_train.hdf5", f"inst-{i:03d}", 0, arrays, attrs)
    return tmp_path / "labels"


def test_a_selector_below_the_constant_on_held_out_init_states_is_not_shipped(tmp_path, monkeypatch):
    from b2ff_policy.selector import cv
    from b2ff_policy.selector.data import split_by_init_state

    labels = _floor_labels(tmp_path)
    groups = cv.load_all([labels])
    held = {g.key for g in split_by_init_state(groups, 0.25, 0)[1]}
    assert held and len(held) < len(groups)
    real = cv.learners

    def fake():
        t = real()
        return {"constant": t["constant"], "logistic(l2=10)": t["logistic(l2=10)"], "cheat": _Cheat(held)}

    monkeypatch.setattr(cv, "learners", fake)
    sm = cv.select_selector(cv.SelectConfig(labels=(labels,), holdout=0.25, folds=5, out=tmp_path / "out"))
    for mode in ("b2ff", "b2ff-abstain"):
        d = sm["decision"][mode]
        assert d["cv_choice"] == "cheat"  # perfect in CV ...
        assert d["shipped"] == "constant" and d["fell_back"]  # ... below the constant where it counts
        meta = json.loads((tmp_path / "out" / mode / "config.json").read_text())
        assert meta["linear"]["kind"] == "constant" and "below the best constant" in meta["note"]
    assert sm["cv"]["cheat"]["b2ff"]["mean"] == pytest.approx(1.0 * 0.625, abs=0.05)  # the best option's rate
    assert (tmp_path / "out" / "cv.md").read_text().count("| constant |") == 1
    # the folds are grouped by init state: no key on two sides
    folds = {}
    for g in groups:
        folds.setdefault(g.key, set()).add(cv.fold_of(g, 5, 0))
    assert all(len(v) == 1 for v in folds.values())


def test_the_simplest_learner_within_one_standard_error_is_chosen():
    from b2ff_policy.selector.cv import one_se_choice

    cv = {
        "big": {"params": 100, "b2ff": {"mean": 0.60, "se": 0.05}},
        "small": {"params": 10, "b2ff": {"mean": 0.56, "se": 0.04}},
        "tiny": {"params": 1, "b2ff": {"mean": 0.50, "se": 0.01}},
    }
    assert one_se_choice(cv, "b2ff") == "small"


# ---------------------------------------------------------------------- b2ff-abstain online


def _shipped_like(tmp_path, margin):
    """A logistic selector for the fake policy ('Fake' suite, its fingerprint), fitted on fake labels."""
    from fake_policies import DeterministicFake

    from b2ff_policy.policies import fingerprint
    from b2ff_policy.selector import cv

    sha = fingerprint(DeterministicFake())["sha"]
    gs = cv.load_all([_floor_labels(tmp_path, d=4, sha=sha)])  # the fake policy's features are 4-d
    m = fit_linear(LinearConfig("logistic", margin=margin), gs)
    meta = {
        "model": {"input_dims": [["Fake", 4]], "offsets": [-1, 0, 1, 2, 4]},
        "lineage": {"policy_sha": {"Fake": [sha]}},
    }
    return m.save(tmp_path / f"sel{margin}", meta)


@pytest.mark.parametrize("margin", [-10.0, 0.0, 10.0])
def test_b2ff_abstain_online_equals_offline_and_shares_the_no_fix_branch(tmp_path, margin):
    """Margin -10: never abstains; +10: always abstains (the no-fix branch, reused, not run again)."""
    from fake_policies import DeterministicFake, FakeInjectEnv, fake_instance

    from b2ff_policy.harness import EvalConfig, run_instance

    sel = _shipped_like(tmp_path, margin)
    cfg = EvalConfig(rules=("no-fix", "b2ff", "b2ff-abstain", "oracle"), selector=str(sel))
    for i in range(3):
        rows = {
            r["rule"]: r
            for r in run_instance(FakeInjectEnv(horizon=100, goal=0.8), DeterministicFake(), fake_instance(i), cfg)
        }
        a, o, nf = rows["b2ff-abstain"], rows["oracle"], rows["no-fix"]
        assert len(a["scores"]) == len(o["labels"]) + 1  # C_f, then no-fix
        pick = choose(np.asarray(a["scores"]), abstain=True)
        assert a["abstained"] == (pick == len(o["labels"]))
        if margin > 0:
            assert a["abstained"] and a["reused"] and a["new_sim_steps"] == 0  # the no-fix branch, shared
            assert a["success"] == nf["success"] and a["modes"] == nf["modes"] and a["chosen_offset"] is None
        elif margin < 0:
            assert not a["abstained"]
        if not a["abstained"]:
            pos = a["candidate_indices"].index(a["chosen_index"])
            assert pos == pick and a["success"] == o["labels"][pos]
        assert rows["b2ff"]["abstained"] is False and len(rows["b2ff"]["scores"]) == len(o["labels"])
    off = EvalConfig(rules=("no-fix", "b2ff-abstain"), selector=str(sel), branching="off")
    plain = {
        r["rule"]: r
        for r in run_instance(FakeInjectEnv(horizon=100, goal=0.8), DeterministicFake(), fake_instance(0), off)
    }
    assert not plain["b2ff-abstain"]["branched"]


def test_rows_carry_the_selector_and_a_resume_with_another_is_refused(tmp_path, monkeypatch):
    from fake_policies import DeterministicFake, FakeInjectEnv, fake_instance

    from b2ff_policy import leaderboard
    from b2ff_policy.harness import EvalConfig, run_instance
    from b2ff_policy.leaderboard.context import with_selectors
    from b2ff_policy.leaderboard.resume import check_selectors
    from b2ff_policy.selector import rule as rule_mod

    a, b = _shipped_like(tmp_path, 0.0), _shipped_like(tmp_path, 10.0)
    rows = run_instance(
        FakeInjectEnv(horizon=100, goal=0.8),
        DeterministicFake(),
        fake_instance(),
        EvalConfig(rules=("no-fix", "b2ff-abstain"), selector=str(a)),
    )
    by = {r["rule"]: r for r in rows}
    assert by["b2ff-abstain"]["selector_sha"] == rule_mod.selector_sha(a) != rule_mod.selector_sha(b)
    assert "selector_sha" not in by["no-fix"]
    done = {("fake", r["instance"], r["rule"], 0, 0): r for r in rows}
    monkeypatch.setattr(rule_mod, "selector_mismatch", lambda *a, **k: None)

    def shas(selector):  # the selector a board of this --selector finds, hashed as its run context does
        cfg = leaderboard.LeaderboardConfig(out=tmp_path, eval=EvalConfig(selector=str(selector)))
        _, _, found = with_selectors(cfg, lambda s: DeterministicFake(), ["Fake"], ("no-fix", "b2ff-abstain"))
        return {r: {s: rule_mod.selector_sha(d) for s, d in by.items()} for r, by in found.items()}

    check_selectors(done, shas(a), tmp_path / "episodes.jsonl")  # the same selector: fine
    with pytest.raises(ValueError, match="of another selector"):
        check_selectors(done, shas(b), tmp_path / "episodes.jsonl")


def test_a_group_thinned_to_its_first_draws_has_their_rates():
    out = np.array([[1, 0, 0, 0, 0, 1], [0, 0, 1, 0, 0, 0], [1, 1, 1, 0, 0, 0], [1, 0, 0, 0, 1, 1]], float)
    g = dataclasses.replace(_group(out[:, :5].mean(0), out[:, 5].mean()), outcomes=out)
    two = g.with_draws(2)
    assert two.draws == 2 and two.rates.tolist() == [0.5, 0.0, 0.5, 0.0, 0.0] and two.no_fix_rate == 0.5
    assert g.with_draws(4) is g and g.with_draws(9) is g


# ---------------------------------------------------------------------- --selector, and the recipe's defaults


def test_selector_takes_a_dir_a_select_selector_output_or_one_dir_per_rule(tmp_path):
    import shutil

    from b2ff_policy.selector.rule import selector_path

    sel = _shipped_like(tmp_path, 0.0)
    out = tmp_path / "select"  # what select-selector writes: one dir per rule
    for rule in ("b2ff", "b2ff-abstain"):
        shutil.copytree(sel, out / rule)
    assert selector_path(None, "b2ff") is None and selector_path((), "b2ff-abstain") is None
    assert selector_path(str(sel), "b2ff") == sel == selector_path((str(sel),), "b2ff-abstain")
    assert selector_path(str(out), "b2ff-abstain") == out / "b2ff-abstain"
    assert selector_path((str(out),), "b2ff") == out / "b2ff"
    per_rule = (f"b2ff={tmp_path / 'x'}", f"b2ff-abstain={sel}")
    assert selector_path(per_rule, "b2ff") == tmp_path / "x" and selector_path(per_rule, "b2ff-abstain") == sel
    assert selector_path((f"b2ff-abstain={sel}",), "b2ff") is None  # a rule not named gets the default
    with pytest.raises(ValueError, match="'oracle' is not a learned rule"):
        selector_path((f"oracle={sel}",), "b2ff")
    with pytest.raises(ValueError, match="one plain dir"):
        selector_path((str(sel), str(out)), "b2ff")


def test_without_selector_the_leaderboard_takes_select_selectors_default_output(tmp_path, monkeypatch):
    """The recipe chains: select-selector writes runs/selector_select/<rule>, which a policy the shipped
    selectors were not made for gets by default; a selector of another policy is refused naming both."""
    import shutil

    from fake_policies import DeterministicFake

    from b2ff_policy.selector.rule import SELECT_OUT, find_selector

    sel = _shipped_like(tmp_path, 0.0)
    meta = json.loads((sel / "config.json").read_text())
    meta["lineage"]["policy"] = {"Fake": ["fake_policies:make_fake"]}
    (sel / "config.json").write_text(json.dumps(meta))
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ValueError, match=r"no selector at runs/selector_select/b2ff"):
        find_selector(DeterministicFake(), "Fake", None, "b2ff")
    shutil.copytree(sel, SELECT_OUT / "b2ff")
    assert find_selector(DeterministicFake(), "Fake", None, "b2ff") == SELECT_OUT / "b2ff"

    class Other(DeterministicFake):
        pass

    with pytest.raises(ValueError, match=r"made for policy 'fake_policies:make_fake' .* not for this one \('mine,x=1'"):
        find_selector(Other(), "Fake", SELECT_OUT / "b2ff", "b2ff", label="mine,x=1")


def test_too_few_init_states_for_the_floor_is_a_clear_error():
    from b2ff_policy.selector.cv import decide

    groups = [_group([0.5, 0.0, 0.0, 0.0, 0.0], 0.5, key=k, seed=k) for k in range(2)]
    with pytest.raises(ValueError, match=r"from 2 \(suite, task, init state\) groups .* collect-labels --n"):
        decide(groups, [], ["constant"], folds=5, holdout=0.2, seed=0, progress=lambda s: None)
