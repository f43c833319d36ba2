"""Registration, suites and instance files: no MuJoCo model is built here."""

from __future__ import annotations

import json
import subprocess
import sys
from collections import Counter

import gymnasium as gym
import pytest

import b2ff_gym
from b2ff_gym.failures import FAILURE_BINS, FAILURE_TYPES
from b2ff_gym.instances import INSTANCE_DIR, SPLITS, generate_instances, load_instances
from b2ff_gym.recoverability import candidate
from b2ff_gym.suites import SUITES, get_suite, num_tasks, task_meta


def test_every_suite_registered_with_and_without_injection():
    assert len(b2ff_gym.ENV_IDS) == 2 * len(SUITES) == 8
    for suite in SUITES.values():
        for inject in (False, True):
            spec = gym.spec(b2ff_gym.env_id(suite.name, inject))
            assert spec.kwargs["inject"] is inject
            assert spec.kwargs["horizon"] == suite.max_episode_steps
    # openpi's LIBERO example convention
    assert {s.name: s.max_episode_steps for s in SUITES.values()} == {
        "Object": 280,
        "Spatial": 220,
        "Goal": 300,
        "Long": 520,
    }
    assert get_suite("Long").libero_name == "libero_10"


def test_unknown_suite_and_task_raise_with_allowed_values():
    with pytest.raises(ValueError, match="Goal"):
        get_suite("Goals")
    with pytest.raises(ValueError, match="0..9"):
        task_meta("Goal", 10)


def test_b2ff_gym_never_imports_torch():
    code = (
        "import sys, b2ff_gym, b2ff_gym.env, b2ff_gym.demo, b2ff_gym.cli; "
        "assert 'torch' not in sys.modules and 'b2ff_policy' not in sys.modules"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.mark.parametrize("suite", list(SUITES))
def test_instance_files_regenerate_identically(suite):
    """Committed = the seeded base instances, each either kept or replaced by the deterministic
    replacement stream of its slot (same type and bin) when the expert could not recover it."""
    fields = ("suite", "split", "id", "task_id", "init_state_id", "failure")
    for split in SPLITS:
        committed, base = load_instances(suite, split), generate_instances(suite, split)
        assert len(committed) == len(base)
        labelled = any(i["recoverable"] is not None for i in committed)
        for k, (c, b) in enumerate(zip(committed, base, strict=True)):
            if not labelled:
                assert c == b
                continue
            expect = candidate(b, k, c.get("replaces", 0))
            assert {f: c[f] for f in fields} == {f: expect[f] for f in fields}
            assert c["recoverable"] is True or (c["recoverable"] is False and "replaces" not in c)


@pytest.mark.parametrize("suite", list(SUITES))
def test_instance_splits_balanced_and_disjoint(suite):
    test, train = load_instances(suite, "test"), load_instances(suite, "train")
    assert len(test) == 150 and len(train) == 100
    types = Counter(i["failure"]["type"] for i in test)
    assert types == dict.fromkeys(FAILURE_TYPES, 50)
    for ftype in FAILURE_TYPES:
        bins = Counter(i["failure"]["bin"] for i in test if i["failure"]["type"] == ftype)
        assert max(bins.values()) - min(bins.values()) <= 1 and len(bins) == len(FAILURE_BINS[ftype])
    acceptance = (
        json.loads((INSTANCE_DIR / "acceptance.json").read_text())
        if (INSTANCE_DIR / "acceptance.json").exists()
        else {}
    )
    missing = acceptance.get(f"{suite}/test", {}).get("tasks_missing", [])
    assert {i["task_id"] for i in test} | set(missing) == set(range(num_tasks(suite)))
    test_pairs = {(i["task_id"], i["init_state_id"]) for i in test}
    assert not test_pairs & {(i["task_id"], i["init_state_id"]) for i in train}
    lo, hi = SUITES[suite].failure_step_range
    assert all(lo <= i["failure"]["step"] <= hi for i in test + train)
    assert len({i["id"] for i in test + train}) == 250


def test_unpad_object_state_of_every_task_layout():
    """Slots then joints, each padded: a task with all the slots but fewer joints included."""
    import numpy as np

    from b2ff_gym.suites import SUITES, suite_max_counts, task_meta, unpad_object_state

    rng = np.random.default_rng(0)
    for suite in SUITES:
        ns, nj = suite_max_counts(suite)
        for t in range(10):
            m = task_meta(suite, t)
            n_obj, n_j = len(m["objects"]), len(m["articulation_joints"])
            exact = rng.normal(size=7 * n_obj + n_j)
            padded = np.zeros(7 * ns + nj)
            padded[: 7 * n_obj], padded[7 * ns : 7 * ns + n_j] = exact[: 7 * n_obj], exact[7 * n_obj :]
            np.testing.assert_array_equal(unpad_object_state(padded, n_obj, n_j, ns, nj), exact)
            np.testing.assert_array_equal(unpad_object_state(exact, n_obj, n_j, ns, nj), exact)
    with pytest.raises(ValueError, match="needs 9"):
        unpad_object_state(np.zeros(10), 1, 2, 3, 2)
