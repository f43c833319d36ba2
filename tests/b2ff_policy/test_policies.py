"""Plug-in policies: specs, the registry, entry points, declared Protocols, what the harness
does with them, and the defects found when an outside policy was wrapped. Fake env and policies only."""

from __future__ import annotations

import numpy as np
import pytest
from fake_policies import (
    DeterministicFake,
    DictMilestones,
    DictPayload,
    FakeForesightPolicy,
    FakeInjectEnv,
    GymWrapped,
    TaskRecorder,
    fake_instance,
    fake_obs,
)

from b2ff_policy.checker import PolicyCheckError, check_foresight_policy
from b2ff_policy.harness import EvalConfig, branching_mode, rule_seed, run_instance
from b2ff_policy.policies import PolicySpec, fingerprint, make_policy
from b2ff_policy.protocol import Milestone, NominalPolicy, Policy, TaskInfo, capabilities
from b2ff_policy.recovery import RecoveryWrapper
from b2ff_policy.rollout import run_policy_episode
from b2ff_policy.rules import make_rule
from b2ff_policy.triggers import make_trigger


def _env(**kw):
    return FakeInjectEnv(horizon=100, goal=0.8, **kw)


# ---------------------------------------------------------------------- specs and the registry
def test_spec_parses_keywords_as_json_and_fills_in_the_suite():
    s = PolicySpec.parse("my_pkg.mod:make , checkpoint=runs/p/{suite}, n=3, t=0.5, flag=true")
    assert s.target == "my_pkg.mod:make"
    assert s.kwargs_for("Goal") == {"checkpoint": "runs/p/Goal", "n": 3, "t": 0.5, "flag": True}
    assert s.label("Long") == "my_pkg.mod:make,checkpoint=runs/p/Long,n=3,t=0.5,flag=true"
    assert PolicySpec.parse(str(s)) == s
    with pytest.raises(ValueError, match="is not KEY=VALUE"):
        PolicySpec.parse("reference,checkpoint")
    with pytest.raises(ValueError, match="repeats a keyword"):
        PolicySpec.parse("reference,a=1,a=2")
    with pytest.raises(ValueError, match="empty policy spec"):
        PolicySpec.parse(" ")


def test_module_factory_spec_gets_the_suite_and_its_keywords():
    p = make_policy("fake_policies:make_fake,noise=0.0", "libero_goal")
    assert isinstance(p, DeterministicFake) and p.suite == "Goal"  # the LIBERO name is normalised
    q = make_policy("fake_policies:make_fake", "Long", noise=0.02)  # keywords from the caller too
    assert type(q) is FakeForesightPolicy and q.noise == 0.02


def test_unknown_policies_and_bad_factories_say_what_is_wrong():
    with pytest.raises(ValueError, match="did you mean 'reference'"):
        make_policy("referenc", "Goal")
    with pytest.raises(ValueError, match="cannot import module 'no_such_pkg'"):
        make_policy("no_such_pkg:make", "Goal")
    with pytest.raises(ValueError, match="has no 'nope'"):
        make_policy("fake_policies:nope", "Goal")
    with pytest.raises(TypeError, match="does not take these arguments"):
        make_policy("fake_policies:make_fake,colour=red", "Goal")
    with pytest.raises(TypeError, match="lacks ForesightPolicy members: feature_dim, reset, predict"):
        make_policy("fake_policies:NotAPolicy", "Goal")


def test_an_installed_package_adds_a_policy_through_the_entry_point_group(tmp_path, monkeypatch):
    """A temporary installed distribution (its dist-info on sys.path, as pip leaves it) with a
    ``b2ff.policies`` entry point: found by name, without editing this project."""
    pkg = tmp_path / "acme_vla"
    pkg.mkdir()
    (pkg / "__init__.py").write_text(
        "from fake_policies import DeterministicFake\n"
        "def make(suite, tag='x'):\n"
        "    p = DeterministicFake(); p.tag = (suite, tag); return p\n"
    )
    dist = tmp_path / "acme_vla-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: acme-vla\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text("[b2ff.policies]\nacme = acme_vla:make\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    p = make_policy("acme,tag=7", "Spatial")
    assert p.tag == ("Spatial", 7)
    with pytest.raises(ValueError, match="known: reference, remote, openpi, image-example, residual, acme"):
        make_policy("acme2", "Spatial")


def test_fingerprint_is_the_policys_own_or_its_class_source():
    fp = fingerprint(FakeForesightPolicy())
    assert fp["class"] == "fake_policies.FakeForesightPolicy" and len(fp["code"]) == 16 and len(fp["sha"]) == 16
    assert fingerprint(FakeForesightPolicy())["sha"] == fp["sha"]  # a pure function of the code

    class Declared(DeterministicFake):
        def __init__(self, version):
            super().__init__()
            self.version = version

        def fingerprint(self):
            return {"version": self.version}

    a, b = fingerprint(Declared(1)), fingerprint(Declared(2))
    assert a["version"] == 1 and a["sha"] != b["sha"] and "code" not in a


# ---------------------------------------------------------------------- declared Protocols
def test_capabilities_check_what_a_policy_declares():
    c = capabilities(FakeForesightPolicy())
    assert (c.deterministic, c.obs_mode, c.renders_milestones, c.accepts_task) == (False, "state", False, False)
    assert capabilities(TaskRecorder()).accepts_task and capabilities(DeterministicFake()).deterministic
    bad = DeterministicFake()
    bad.deterministic = "yes"
    with pytest.raises(TypeError, match="deterministic must be a bool"):
        capabilities(bad)
    img = DeterministicFake()
    img.obs_mode = "depth"
    with pytest.raises(ValueError, match="obs_mode 'depth' is not one of state, rgb, rgb\\+state"):
        capabilities(img)


def test_a_policy_without_deterministic_runs_unbranched_and_says_so():
    rows = run_instance(_env(), FakeForesightPolicy(noise=0.0), fake_instance(), EvalConfig(rules=("no-fix", "random")))
    assert not any(r["branched"] for r in rows)
    assert branching_mode(FakeForesightPolicy(), _env(), "auto") == (
        False,
        "unbranched: the policy does not declare deterministic = True; every rule ran from reset",
    )
    assert branching_mode(DeterministicFake(), _env(), "auto")[0]


def test_both_the_nominal_mode_and_the_wrapper_are_policies():
    w = RecoveryWrapper(DeterministicFake(), make_rule("no-fix"), make_trigger("controlled"))
    n = NominalPolicy(DeterministicFake())
    assert isinstance(w, Policy) and isinstance(n, Policy)
    env = _env()
    a = run_policy_episode(env, n, {})
    b = run_policy_episode(env, DeterministicFake(), {})  # a ForesightPolicy runs in its nominal mode
    c = run_policy_episode(env, w, {})  # the wrapper (no-fix = nominal) gives that episode too
    assert a["success"] == b["success"] == c["success"] and a["steps"] == b["steps"] == c["steps"]


# ---------------------------------------------------------------------- defect: random was "fixed +4"
def test_random_picks_different_slots_across_instances_and_seeds():
    for seed in (0, 1, 2):
        chosen = []
        for i in range(12):
            inst = fake_instance(i)
            rows = run_instance(_env(), DeterministicFake(), inst, EvalConfig(rules=("random",), seed=seed))
            chosen.append(rows[0]["chosen_offset"])
        assert len(set(chosen)) >= 3, (seed, chosen)  # 5 candidates; the old code gave +4 every time
    assert rule_seed(0, "a") != rule_seed(0, "b") and rule_seed(0, "a") != rule_seed(1, "a")
    assert rule_seed(3, "fake-001") == rule_seed(3, "fake-001")


def test_the_rule_rng_is_the_same_for_every_rule_of_an_instance():
    """Paired design: branched (forked rng) and unbranched (fresh wrapper each) draw the same."""
    inst = fake_instance(5)
    rules = ("random", "jittered-nominal", "no-fix")
    a = run_instance(_env(), DeterministicFake(), inst, EvalConfig(rules=rules, seed=4))
    b = run_instance(_env(), DeterministicFake(), inst, EvalConfig(rules=rules, seed=4, branching="off"))
    for x, y in zip(a, b, strict=True):
        assert (x["chosen_offset"], x["success"], x["sim_steps"]) == (y["chosen_offset"], y["success"], y["sim_steps"])


# ---------------------------------------------------------------------- found when an outside policy was wrapped
def test_run_instance_accepts_a_wrapped_env():
    rows = run_instance(
        GymWrapped(_env()), DeterministicFake(), fake_instance(), EvalConfig(rules=("no-fix", "oracle"))
    )
    assert rows[0]["branched"] and len(rows[1]["labels"]) == 5

    class NoSnapshots:
        def __init__(self):
            self.unwrapped = self
            self.action_chunk = 5

    with pytest.raises(TypeError, match="has no snapshot\\(\\)/restore\\(\\)"):
        run_instance(NoSnapshots(), DeterministicFake(), fake_instance(), EvalConfig(rules=("oracle",)))


def test_reset_receives_the_task_metadata_and_old_policies_keep_working():
    p = TaskRecorder()
    run_instance(_env(), p, fake_instance(), EvalConfig(rules=("no-fix",)))
    assert p.tasks and isinstance(p.tasks[0], TaskInfo)
    assert (p.tasks[0].suite, p.tasks[0].instruction) == ("Fake", "fake")
    info = {"instruction": "x", "task_id": 3, "object_names": ["a", "b"], "object_mask": [1, 1, 0]}
    t = TaskInfo.from_info(info, suite="Goal")
    assert t.task_id == 3 and t.object_names == ("a", "b") and t.object_mask.tolist() == [True, True, False]
    # FakeForesightPolicy.reset has no task keyword: it is not passed
    run_instance(_env(), DeterministicFake(), fake_instance(), EvalConfig(rules=("no-fix",)))


def test_a_chunk_length_mismatch_is_named_before_anything_runs():
    with pytest.raises(
        ValueError, match="env runs chunks of 4 steps; the policy's are 5: make the env with action_chunk=5"
    ):
        run_instance(FakeInjectEnv(L=4), DeterministicFake(), fake_instance(), EvalConfig(rules=("no-fix",)))


def test_checker_names_the_problem_with_dict_payloads_int64_lengths_and_identical_observations():
    obs = [fake_obs(0), fake_obs(1)]
    rep = check_foresight_policy(DictMilestones(), obs, "x")  # dict payloads pass (was: ambiguous truth value)
    assert rep["milestone_bytes"] == 4 * 2 + 4 * 4
    p = DeterministicFake()
    p.chunk_length = np.int64(5)
    assert check_foresight_policy(p, obs, "x")["chunk_length"] == 5  # was: "must be positive ints, got 10"
    p.chunk_length = np.int64(0)
    with pytest.raises(PolicyCheckError, match="chunk_length must be positive, got 0"):
        check_foresight_policy(p, obs, "x")
    p.chunk_length = 5.0
    with pytest.raises(PolicyCheckError, match="chunk_length must be a positive int, got 5.0 of type float"):
        check_foresight_policy(p, obs, "x")
    with pytest.raises(ValueError, match="two \\*different\\* observations"):
        check_foresight_policy(DeterministicFake(), [fake_obs(0), fake_obs(0)], "x")

    class NaNField(DictMilestones):
        def imagine(self, m):
            v = super().imagine(m)
            return Milestone({"codes": v.payload["codes"], "x": np.full(4, np.nan, np.float32)})

    with pytest.raises(PolicyCheckError, match="non-finite payload\\['x'\\]"):
        check_foresight_policy(NaNField(), obs, "x")


def test_jittered_nominal_uses_the_policys_own_jitter():
    DictMilestones.jittered = 0
    rows = run_instance(_env(), DictMilestones(), fake_instance(), EvalConfig(rules=("jittered-nominal",)))
    assert rows[0]["error"] is None and DictMilestones.jittered == 5  # one per recovery chunk (W = 5)
    # a dict payload and no jitter of its own: nothing the default can perturb sensibly
    with pytest.raises(ValueError, match="jittered-nominal needs a float array payload"):
        run_instance(_env(), DictPayload(), fake_instance(), EvalConfig(rules=("jittered-nominal",)))


def test_milestone_nbytes_counts_images_and_dict_payloads():
    m = Milestone(payload={"a": np.zeros(3, np.float32), "b": np.zeros(2, np.int16)})
    assert m.nbytes == 12 + 4
    m2 = Milestone(payload=np.zeros(4, np.float32), images={"agentview_image": np.zeros((8, 8, 3), np.uint8)})
    assert m2.nbytes == 16 + 192
    assert m.equals(Milestone(payload={"a": np.zeros(3, np.float32), "b": np.zeros(2, np.int16)}))
    assert not m.equals(Milestone(payload={"a": np.zeros(3, np.float32)}))


def test_rules_that_need_the_policy_are_bound_once_at_creation(monkeypatch):
    """The binding step (registry.Binds): a rule bound to the run's policy and suite before any episode."""
    from b2ff_policy import rules

    bound = []

    class NeedsPolicy(rules.FixedOffset):
        def __init__(self):
            super().__init__("needs-policy", 0)

        def bind(self, *, policy, suite):
            bound.append((type(policy).__name__, suite))

    monkeypatch.setitem(rules.RULES, "needs-policy", NeedsPolicy)
    rows = run_instance(_env(), DeterministicFake(), fake_instance(), EvalConfig(rules=("needs-policy", "no-fix")))
    assert rows[0]["chosen_offset"] == 0
    assert bound and set(bound) == {("DeterministicFake", "Fake")}
    n = len(bound)
    make_rule("needs-policy")  # no policy given: nothing to bind
    assert len(bound) == n


def test_the_fake_env_implements_the_declared_snapshot_protocol():
    from b2ff_gym.snapshot import Snapshotable, find_snapshotable

    env = _env()
    assert isinstance(env, Snapshotable) and find_snapshotable(GymWrapped(env)) is env


def test_oracle_context_stores_dict_payloads_field_by_field(tmp_path):
    from b2ff_policy import oracle_data

    rows = run_instance(_env(), DictMilestones(), fake_instance(), EvalConfig(rules=("oracle",)), want_context=True)
    ctx = rows[0]["_context"]
    assert ctx["candidate_payloads/codes"].dtype == np.int16 and ctx["candidate_payloads/x"].shape == (5, 4)
    oracle_data.write_sample(tmp_path / "o.hdf5", "fake-000", 0, ctx, {"policy": "p"})  # HDF5 takes it
    (s,) = oracle_data.load_oracle_dataset(tmp_path / "o.hdf5")
    assert np.array_equal(s["candidate_payloads/x"], ctx["candidate_payloads/x"])


def test_declared_observation_keys_are_checked_against_the_env():
    import gymnasium as gym

    env = _env()
    env.observation_space = gym.spaces.Dict({"state": gym.spaces.Box(-1, 1, (16,))})
    p = DeterministicFake()
    p.obs_keys = ("state",)
    run_instance(env, p, fake_instance(), EvalConfig(rules=("no-fix",)))  # has what it reads
    p.obs_keys, p.obs_mode = ("agentview_image",), "rgb"
    with pytest.raises(ValueError, match="reads agentview_image, which the env does not observe .* obs_mode='rgb'"):
        run_instance(env, p, fake_instance(), EvalConfig(rules=("no-fix",)))
