"""provenance.json of a run directory: written with every field, resumes checked against it (fake rows)."""

from __future__ import annotations

import hashlib
import json
import sys

import pytest

from b2ff_policy import leaderboard, provenance
from b2ff_policy.harness import EvalConfig
from b2ff_policy.leaderboard import LeaderboardConfig, run_leaderboard

SPEC = "fake_policies:make_fake"  # no MuJoCo, no torch model: the workers below make no env


def _fake_worker(job) -> list[dict]:
    """The leaderboard worker's rows without an episode: no-fix fails, every other rule succeeds."""
    from b2ff_policy.policies import PolicySpec, fingerprint, make_policy
    from b2ff_policy.runs import machine

    spec = PolicySpec.parse(job.policy)
    fp = fingerprint(make_policy(spec, job.suite))
    return [
        {
            "policy": spec.label(job.suite),
            "instance": inst["id"],
            "rule": rule,
            "seed": job.config.seed,
            "draw": j,
            "suite": job.suite,
            "task_id": inst["task_id"],
            "type": inst["failure"]["type"],
            "bin": inst["failure"]["bin"],
            "success": rule != "no-fix",
            "injected": True,
            "sim_steps": 10,
            "new_sim_steps": 10,
            "policy_sha": fp["sha"],
            "policy_fingerprint": fp,
            "machine": machine(),
        }
        for inst, rules, draws in job.items
        for rule in rules
        for j in draws
    ]


@pytest.fixture
def board(tmp_path, monkeypatch):
    monkeypatch.setattr(leaderboard.run, "worker", _fake_worker)  # one worker runs in-process
    return LeaderboardConfig(
        suites=("Object",),
        policy=SPEC,
        n=3,
        eval=EvalConfig(rules=("no-fix", "fixed-current")),
        workers=1,
        qualitative=0,
        out=tmp_path,
    )


def _drop_rows(cfg: LeaderboardConfig, keep: int) -> None:
    """Keep the first ``keep`` rows: a resume has rows to add."""
    path = cfg.out / "episodes.jsonl"
    path.write_text("".join(path.read_text().splitlines(keepends=True)[:keep]))


def _with_mujoco(monkeypatch, version: str) -> None:
    real = provenance._version
    monkeypatch.setattr(provenance, "_version", lambda m: version if m == "mujoco" else real(m))


def test_provenance_json_has_every_field_and_results_their_schema(board):
    from b2ff_gym.instances import instance_path

    run_leaderboard(board)
    doc = json.loads((board.out / "provenance.json").read_text())
    assert doc["schema"] == provenance.PROVENANCE_SCHEMA and doc["mixed"] == [] and len(doc["runs"]) == 1
    run = doc["runs"][0]
    assert run["b2ff"]["version"] and set(run["b2ff"]) == {"version", "git"}  # git: None outside a checkout
    assert {"mujoco", "robosuite", "libero", "numpy", "torch"} <= set(run["versions"])
    assert run["versions"]["numpy"] == __import__("numpy").__version__
    assert run["machine"]["cpu"] and run["machine"]["simd"]
    rows = [json.loads(x) for x in (board.out / "episodes.jsonl").read_text().splitlines()]
    assert run["rows"] == len(rows) == 6
    assert run["policy"] == SPEC and run["policies"]["Object"] == rows[0]["policy_fingerprint"]
    assert run["selectors"] == {}  # no learned rule on this board
    want = hashlib.sha256(instance_path("Object", "test").read_bytes()).hexdigest()
    assert run["split"] == "test" and run["instances"] == {"object_test.jsonl": want}
    assert run["command"] == sys.argv
    assert json.loads((board.out / "leaderboard.json").read_text())["schema"] == provenance.LEADERBOARD_SCHEMA
    md = (board.out / "leaderboard.md").read_text()
    assert md.splitlines()[0] == "<!-- schema: b2ff-leaderboard/1 -->"
    assert provenance.without_schema_comment(md).startswith("# B2FF leaderboard")


def test_resume_with_the_same_provenance_adds_a_session(board):
    run_leaderboard(board)
    _drop_rows(board, 2)
    run_leaderboard(board)
    doc = provenance.read(board.out)
    assert [r["rows"] for r in doc["runs"]] == [6, 4] and doc["mixed"] == []
    run_leaderboard(board)  # nothing left to run: no session, nothing checked
    assert len(provenance.read(board.out)["runs"]) == 2


def test_resume_under_another_mujoco_is_refused_unless_allowed_and_then_recorded(board, monkeypatch):
    run_leaderboard(board)
    _drop_rows(board, 2)
    _with_mujoco(monkeypatch, "9.9.9")
    with pytest.raises(ValueError, match=r"mujoco: .* there, 9\.9\.9 now.*--allow-mixed"):
        run_leaderboard(board)
    assert len((board.out / "episodes.jsonl").read_text().splitlines()) == 2  # refused before any row
    assert len(provenance.read(board.out)["runs"]) == 1
    run_leaderboard(LeaderboardConfig(**{**board.__dict__, "allow_mixed": True}))
    doc = provenance.read(board.out)
    assert doc["mixed"] == ["mujoco"] and [r["versions"]["mujoco"] for r in doc["runs"]][1] == "9.9.9"
    assert "differ in mujoco" in (board.out / "leaderboard.md").read_text()  # the board says it is mixed
    _drop_rows(board, 2)
    monkeypatch.undo()  # the first session's mujoco again: the directory is mixed, so still refused
    monkeypatch.setattr(leaderboard.run, "worker", _fake_worker)
    with pytest.raises(ValueError, match="--allow-mixed"):
        run_leaderboard(board)


def test_resume_with_another_policy_is_refused(board):
    run_leaderboard(board)
    other = LeaderboardConfig(**{**board.__dict__, "policy": f"{SPEC},noise=0.0"})
    with pytest.raises(ValueError, match=r"policy: fake_policies:make_fake there.*--allow-mixed"):
        run_leaderboard(other)
    run_leaderboard(LeaderboardConfig(**{**other.__dict__, "allow_mixed": True}))
    assert provenance.read(board.out)["mixed"] == ["policy"]


def test_check_resume_names_a_changed_fingerprint_and_instance_file(board):
    physics = {"physics": "exact", "from": "start"}
    new = provenance.provenance(board.policy, board.split, physics, ["Object"], policies={"Object": {"sha": "a" * 16}})
    doc = provenance.check_resume(None, new, allow_mixed=False)
    assert doc["schema"] == provenance.PROVENANCE_SCHEMA and doc["runs"] == [new]
    later = {**new, "policies": {"Object": {"sha": "b" * 16}}, "instances": {"object_test.jsonl": "c"}}
    with pytest.raises(ValueError, match="policy fingerprint on Object: a+ there, b+ now; instances object_test"):
        provenance.check_resume(doc, later, allow_mixed=False)
    mixed = provenance.check_resume(doc, later, allow_mixed=True)
    assert provenance.mixed(mixed["runs"]) == ["instances object_test.jsonl", "policy fingerprint on Object"]
    assert provenance.check_resume(doc, {**new, "policies": {}}, allow_mixed=False)  # a suite not run yet


def test_resume_under_another_physics_is_refused_even_when_mixing_is_allowed(board):
    import dataclasses

    run_leaderboard(board)
    _drop_rows(board, 2)
    split = dataclasses.replace(board.eval, physics="split")
    for allow in (False, True):
        cfg = LeaderboardConfig(**{**board.__dict__, "eval": split, "allow_mixed": allow})
        with pytest.raises(ValueError, match="rows made with physics=exact from start; now physics=split from start"):
            run_leaderboard(cfg)
    assert len((board.out / "episodes.jsonl").read_text().splitlines()) == 2  # refused before any row
    run_leaderboard(board)  # the same physics resumes
    doc = provenance.read(board.out)
    assert [r["physics"] for r in doc["runs"]] == [{"physics": "exact", "from": "start"}] * 2
    # a session from before the field is exact's; another mode is a difference check_resume names
    now = provenance.provenance(board.policy, board.split, {"physics": "split", "from": "start"}, ["Object"])
    old = {**doc, "runs": [{k: v for k, v in r.items() if k != "physics"} for r in doc["runs"]]}
    with pytest.raises(ValueError, match="physics: exact from start there, split from start now"):
        provenance.check_resume(old, now, allow_mixed=False)
