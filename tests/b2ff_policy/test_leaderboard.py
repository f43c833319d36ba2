"""Leaderboard statistics and report files; a real short leaderboard run (ci_slow)."""

from __future__ import annotations

import csv
import json
import math

import pytest

from b2ff_policy import board_render
from b2ff_policy.board import report
from b2ff_policy.harness import EvalConfig
from b2ff_policy.leaderboard import LeaderboardConfig, balanced, per_suite_n
from b2ff_policy.stats import mcnemar_exact, wilson

ORACLE = "oracle"  # the candidate oracle (rules.CandidateOracle)


def test_wilson_interval_known_values():
    lo, hi = wilson(8, 10)
    assert lo == pytest.approx(0.4902, abs=1e-3) and hi == pytest.approx(0.9433, abs=1e-3)
    assert wilson(0, 5)[0] == 0.0 and wilson(5, 5)[1] == 1.0
    assert all(math.isnan(x) for x in wilson(0, 0))


def test_exact_mcnemar():
    assert mcnemar_exact(0, 0) == 1.0
    assert mcnemar_exact(5, 0) == pytest.approx(2 / 32)  # all 5 discordant pairs one way
    assert mcnemar_exact(3, 3) == 1.0
    assert mcnemar_exact(10, 2) == pytest.approx(0.0386, abs=1e-3)


def _inst(i, t):
    return {"id": f"x-{i}", "suite": "Object", "task_id": 0, "failure": {"type": t, "bin": 0}}


def test_balanced_interleaves_failure_types():
    insts = [_inst(i, "gripper_xy") for i in range(5)] + [_inst(10 + i, "object_xy") for i in range(5)]
    insts.append({**_inst(99, "object_laydown"), "recoverable": False})
    got = balanced(insts, 4)
    assert [g["failure"]["type"] for g in got] == ["gripper_xy", "object_xy"] * 2
    assert len(balanced(insts, 0)) == 10  # 0: the whole split, recoverable only


def test_quick_default_splits_twelve_instances_over_the_suites():
    assert [per_suite_n(None, k) for k in (1, 2, 3, 4, 8)] == [12, 6, 3, 3, 3]  # whole type rounds, >= 1 each
    assert per_suite_n(5, 4) == 5 and per_suite_n(0, 4) == 0  # an explicit n is per suite
    with pytest.raises(ValueError, match="n must be"):
        LeaderboardConfig(n=-1).validate()


def test_report_counts_pairs_and_writes_every_file(tmp_path):
    cfg = LeaderboardConfig(out=tmp_path, suites=("Object",))
    types = ["gripper_xy", "object_xy", "object_laydown"] * 2
    insts = {"Object": [_inst(i, t) for i, t in enumerate(types)]}
    nofix = [True, False, False, True, False, False]
    fixed = [True, True, True, True, False, True]
    done = {}
    for i, inst in enumerate(insts["Object"]):
        for rule, ok in (("no-fix", nofix[i]), ("fixed-current", fixed[i]), (ORACLE, nofix[i] or fixed[i])):
            row = {
                "instance": inst["id"],
                "rule": rule,
                "type": inst["failure"]["type"],
                "success": ok,
                "injected": True,
                "sim_steps": 100,
            }
            row["new_sim_steps"] = 100 if rule == "no-fix" else 40
            if rule == ORACLE:
                row["candidate_sim_steps"] = [100, 100]
            done[("ck", inst["id"], rule, 0, 0)] = row
    sm = _report(cfg, ["Object"], {"Object": "ck"}, insts, ("no-fix", "fixed-current", ORACLE), done)
    c = sm["cells"]["fixed-current"]
    assert (c["Object/all"]["k"], c["Object/all"]["n"]) == (5, 6) and c["Object/object_xy"]["k"] == 1
    t = sm["mcnemar_vs_no_fix"]["fixed-current"]["Object"]
    assert (t["rule_only"], t["no_fix_only"]) == (3, 0) and t["p"] == pytest.approx(0.25)
    assert sm["sim_steps"]["executed"] == 6 * 180 and sm["sim_steps"]["independent"] == 6 * 400
    md = (tmp_path / "leaderboard.md").read_text()
    assert "| fixed-current | 83.3 [44–97]" in md and "**oracle (C_f)**" in md and "**oracle (C_f ∪ no-fix)**" in md
    assert "## Over" not in md  # one draw: no board over draws
    rows = list(csv.DictReader(open(tmp_path / "leaderboard.csv")))
    assert len(rows) == 4 * 4 and {r["rule"] for r in rows} == {"no-fix", "fixed-current", ORACLE, "oracle+no-fix"}
    assert json.loads((tmp_path / "leaderboard.json").read_text())["instances"] == {"Object": 6}
    assert (tmp_path / "success_by_type.png").stat().st_size > 10_000


def test_uninjected_instances_leave_the_rates_and_the_pairs(tmp_path):
    """An instance whose failure was not injected under the policy tests no recovery: listed apart in the
    header, out of every cell and McNemar pair (it used to count as a failure of every rule)."""
    cfg = LeaderboardConfig(out=tmp_path, suites=("Object",))
    insts = {"Object": [_inst(i, t) for i, t in enumerate(["gripper_xy", "object_xy", "object_laydown"] * 2)]}
    injected = [True, True, False, True, True, False]
    nofix = [True, False, False, True, False, False]
    fixed = [True, True, False, False, False, True]
    done = {}
    for i, inst in enumerate(insts["Object"]):
        for rule, ok in (("no-fix", nofix[i]), ("fixed-current", fixed[i])):
            done[("ck", inst["id"], rule, 0, 0)] = {
                "instance": inst["id"],
                "rule": rule,
                "type": inst["failure"]["type"],
                "success": ok,
                "injected": injected[i],
                "sim_steps": 100,
            }
    sm = _report(cfg, ["Object"], {"Object": "ck"}, insts, ("no-fix", "fixed-current"), done)
    assert sm["uninjected"] == {"Object": ["x-2", "x-5"]} and sm["rated_instances"] == {"Object": 4}
    c = sm["cells"]["fixed-current"]["Object/all"]
    assert (c["k"], c["n"]) == (2, 4)  # x-5 succeeded but is not counted: nothing was injected there
    assert sm["cells"]["no-fix"]["Object/object_laydown"]["n"] == 0  # both laydowns uninjected
    t = sm["mcnemar_vs_no_fix"]["fixed-current"]["Object"]
    assert (t["pairs"], t["rule_only"], t["no_fix_only"]) == (4, 1, 1)
    md = (tmp_path / "leaderboard.md").read_text()
    assert "2 instance(s) not injected" in md and "`x-2`, `x-5`" in md


def test_report_says_when_a_suite_ran_unbranched(tmp_path):
    cfg = LeaderboardConfig(out=tmp_path, suites=("Object",))
    insts = {"Object": [_inst(0, "gripper_xy")]}
    why = "unbranched: the policy does not declare deterministic = True; every rule ran from reset"
    row = {"instance": "x-0", "rule": "no-fix", "type": "gripper_xy", "success": True, "injected": True}
    sm = _report(
        cfg,
        ["Object"],
        {"Object": "p"},
        insts,
        ("no-fix",),
        {("p", "x-0", "no-fix", 0, 0): {**row, "branching": why, "sim_steps": 9}},
    )
    assert sm["branching"] == {"Object": [why]}
    assert f"- Object: {why}." in (tmp_path / "leaderboard.md").read_text()


def test_online_rows_sit_beside_the_controlled_ones_and_pair_with_no_fix(tmp_path):
    """``--trigger online``: every rule also as ``rule@online``, paired against the controlled no-fix."""
    from b2ff_policy.leaderboard.worker import by_trigger
    from b2ff_policy.triggers import parse_rule_label, rule_label

    assert rule_label("b2ff", "controlled") == "b2ff" and rule_label("b2ff", "online") == "b2ff@online"
    assert parse_rule_label("b2ff@online") == ("b2ff", "online") and parse_rule_label("oracle") == (
        "oracle",
        "controlled",
    )
    assert by_trigger(("no-fix", "b2ff", "no-fix@online", "b2ff@online")) == {
        "controlled": ("no-fix", "b2ff"),
        "online": ("no-fix", "b2ff"),
    }
    cfg = LeaderboardConfig(out=tmp_path, suites=("Object",))
    insts = {"Object": [_inst(i, "gripper_xy") for i in range(4)]}
    outcome = {"no-fix": [True, False, False, True], "fixed-current": [True, True, False, True]}
    outcome["fixed-current@online"] = [False, True, False, True]
    done = {}
    for rule, oks in outcome.items():
        for inst, ok in zip(insts["Object"], oks, strict=True):
            row = {"instance": inst["id"], "rule": rule, "type": "gripper_xy", "success": ok, "injected": True}
            done[("ck", inst["id"], rule, 0, 0)] = row | {"sim_steps": 10}
    sm = _report(cfg, ["Object"], {"Object": "ck"}, insts, tuple(outcome), done)
    t = sm["mcnemar_vs_no_fix"]["fixed-current@online"]["Object"]
    assert (t["rule_only"], t["no_fix_only"]) == (1, 1)
    assert "| fixed-current@online | 50.0" in (tmp_path / "leaderboard.md").read_text()


def test_standard_instances_are_rated_without_an_injection(tmp_path):
    from b2ff_gym.instances import load_instances

    std = load_instances("Object", "standard")
    assert len(std) == 500 and len({i["id"] for i in std}) == 500
    assert [i["task_id"] for i in std[:10]] == list(range(10)) and all(i["failure"] is None for i in std)
    assert {i["init_state_id"] for i in std} == set(range(50))
    cfg = LeaderboardConfig(out=tmp_path, suites=("Object",), split="standard")
    insts = {"Object": std[:3]}
    done = {
        ("ck", i["id"], "no-fix", 0, 0): {"instance": i["id"], "rule": "no-fix", "type": "none", "success": ok}
        | {"injected": False, "sim_steps": 5}
        for i, ok in zip(std[:3], (True, True, False), strict=True)
    }
    sm = _report(cfg, ["Object"], {"Object": "ck"}, insts, ("no-fix",), done)
    assert sm["uninjected"] == {"Object": []} and sm["cells"]["no-fix"]["Object/all"]["k"] == 2


@pytest.mark.slow
@pytest.mark.ci_slow
def test_real_short_leaderboard_run_and_resume(tmp_path):
    from b2ff_policy.leaderboard import run_leaderboard
    from b2ff_policy.oracle_data import label_mix, load_oracle_dataset

    cfg = LeaderboardConfig(
        suites=("Object",),
        n=1,
        eval=EvalConfig(rules=("no-fix", "fixed-current", ORACLE)),
        workers=1,
        qualitative=1,
        out=tmp_path,
    )
    sm = run_leaderboard(cfg)
    assert sm["instances"] == {"Object": 1} and sm["missing_rows"] == 0
    lines = (tmp_path / "episodes.jsonl").read_text().splitlines()
    assert len(lines) == 3
    rows = {json.loads(x)["rule"]: json.loads(x) for x in lines}
    assert rows["fixed-current"]["chosen_offset"] == 0 and rows["no-fix"]["chosen_offset"] is None
    o = rows[ORACLE]
    assert o["success"] == any(o["labels"]) and len(o["labels"]) == len(o["candidate_indices"])
    fc = rows["fixed-current"]  # it held candidate f + 0: the oracle ran that same branch
    assert fc["success"] == o["labels"][o["candidate_indices"].index(fc["chosen_index"])]
    samples = load_oracle_dataset(tmp_path / "oracle_Object_test.hdf5")
    assert len(samples) == 1 and sum(label_mix(samples).values()) == 1
    assert bool(samples[0]["attrs"]["no_fix_success"]) == rows["no-fix"]["success"]  # the same context, no fix
    q = sm["qualitative"][0]
    assert all(v["matches_leaderboard"] for v in q["videos"])  # the rendered replay is the same episode
    assert (tmp_path / q["filmstrip"]).exists() and all(
        (tmp_path / v["mp4"]).stat().st_size > 1000 for v in q["videos"]
    )
    # a second run finds everything done: no new episodes
    sm2 = run_leaderboard(LeaderboardConfig(**{**cfg.__dict__, "qualitative": 0}))
    assert sm2["ran_instances"] == 0 and len((tmp_path / "episodes.jsonl").read_text().splitlines()) == 3
    # rows carry the policy's own fingerprint (weights and code); rows of another version are refused
    from b2ff_policy.reference.policy import checkpoint_fingerprint, shipped_checkpoint

    assert {r["policy"] for r in rows.values()} == {"reference"}
    fp = rows["no-fix"]["policy_fingerprint"]
    assert fp["weights"] == checkpoint_fingerprint(shipped_checkpoint("Object")) and fp["code"]
    assert {r["policy_sha"] for r in rows.values()} == {fp["sha"]}
    edited = [json.loads(x) for x in lines]
    edited[0]["policy_sha"] = "0" * 16
    (tmp_path / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in edited))
    with pytest.raises(ValueError, match="another version of policy 'reference'"):
        run_leaderboard(LeaderboardConfig(**{**cfg.__dict__, "qualitative": 0}))


def test_resuming_into_rows_without_a_fingerprint_is_refused(tmp_path):
    from b2ff_policy.leaderboard.resume import check_fingerprint
    from b2ff_policy.policies import fingerprint, make_policy

    done = {("reference", "i0", "no-fix", 0): {"instance": "i0", "rule": "no-fix"}}  # no policy_sha
    made = []

    def sha(s):
        made.append(s)
        return fingerprint(make_policy("reference", s))["sha"]

    with pytest.raises(ValueError, match="without a fingerprint"):
        check_fingerprint(done, "Object", "reference", {"i0"}, tmp_path / "e.jsonl", lambda: sha("Object"))
    check_fingerprint(done, "Object", "reference", {"other"}, tmp_path / "e.jsonl", lambda: sha("Object"))
    assert made == []  # no rows of these instances: the policy is not even made or fingerprinted


def test_collect_labels_needs_the_no_fix_and_oracle_rules(tmp_path):
    from b2ff_policy.selector.labels import LabelsConfig, collect_labels

    board = LeaderboardConfig(out=tmp_path, eval=EvalConfig(rules=("no-fix", "random")))
    with pytest.raises(ValueError, match="lacks oracle"):
        collect_labels(board)
    made = LabelsConfig(policy="mine", draws=3, out=tmp_path).board()
    assert made.split == "train" and made.eval.rule_names() == ("no-fix", "oracle") and made.oracle_draws
    assert (made.policy, made.eval.draws, made.out, made.qualitative) == ("mine", 3, tmp_path, 0)


def test_b2ff_is_left_out_with_a_note_without_a_matching_selector_and_an_error_when_asked_for(tmp_path):
    from b2ff_policy.leaderboard.context import with_selectors
    from b2ff_policy.policies import make_policy
    from b2ff_policy.rules import RULES

    spec = "fake_policies:make_fake"  # a third-party policy: no selector trained for it
    cfg = LeaderboardConfig(out=tmp_path, policy=spec)

    def policy_of(s):
        return make_policy(spec, s)

    rules, notes, found = with_selectors(cfg, policy_of, ["Object"], tuple(RULES))
    assert rules == tuple(r for r in RULES if r not in ("b2ff", "b2ff-abstain"))
    assert len(notes) == 2 and notes[0].startswith("rule 'b2ff' left out:")
    assert notes[1].startswith("rule 'b2ff-abstain' left out:") and found == {}
    asked = LeaderboardConfig(out=tmp_path, eval=EvalConfig(rules=("no-fix", "b2ff")))
    with pytest.raises(ValueError, match="rule 'b2ff'"):
        with_selectors(asked, policy_of, ["Object"], ("no-fix", "b2ff"))


def _report(cfg, suites, labels, insts, rules, done, **kw):
    """``board.report`` on a config's fields, written into its ``out`` as the leaderboard does."""
    sm = report(suites, labels, insts, rules, done, seed=cfg.eval.seed, draws=cfg.eval.draws, **kw)
    board_render.write(cfg.out, sm)
    return sm
