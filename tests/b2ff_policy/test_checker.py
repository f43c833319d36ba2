"""The foresight-policy conformance checker accepts a conforming policy and names each violation."""

from __future__ import annotations

import pytest
from fake_policies import FakeForesightPolicy, IgnoresMilestone, StuckBank, Unseeded, WrongDtype, fake_obs

from b2ff_policy.checker import PolicyCheckError, check_foresight_policy
from b2ff_policy.protocol import ForesightPolicy

OBS = [fake_obs(0), fake_obs(1)]


def test_conforming_fake_policy_passes():
    p = FakeForesightPolicy()
    assert isinstance(p, ForesightPolicy)
    report = check_foresight_policy(p, OBS, "do it")
    assert report == {"chunk_length": 5, "feature_dim": 4, "milestone_bytes": 16, "bank_bytes": 64}


@pytest.mark.parametrize(
    ("policy", "match"),
    [
        (IgnoresMilestone(), "same chunk for every milestone"),
        (WrongDtype(), "float32 actions, got float64"),
        (Unseeded(), "not deterministic"),
        (StuckBank(), "does not progress"),
    ],
    ids=["ignores-milestone", "wrong-dtype", "unseeded", "stuck-bank"],
)
def test_violations_are_named(policy, match):
    with pytest.raises(PolicyCheckError, match=match):
        check_foresight_policy(policy, OBS, "do it")


def test_missing_methods_are_listed():
    class Half:
        chunk_length = 5

        def predict(self, obs):
            raise NotImplementedError

    with pytest.raises(PolicyCheckError, match="lacks ForesightPolicy members: feature_dim, reset, act"):
        check_foresight_policy(Half(), OBS, "x")


def test_needs_two_observations():
    with pytest.raises(ValueError, match="at least two observations"):
        check_foresight_policy(FakeForesightPolicy(), OBS[:1], "x")
