"""README "B2FF for your own policy" as one recipe, through the CLI on the image example policy (tiny n):
``collect-labels --policy SPEC`` -> ``select-selector`` -> ``leaderboard --rules no-fix b2ff b2ff-abstain``,
each reading by default what the one before wrote; a selector made for another policy is refused."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import h5py
import pytest

POLICY = "image-example"


def _b2ff(cwd: Path, *args: str) -> subprocess.CompletedProcess:
    done = subprocess.run([sys.executable, "-m", "b2ff_policy.cli", *args], cwd=cwd, capture_output=True, text=True)
    return done


@pytest.mark.slow
@pytest.mark.ci_slow
def test_the_recipe_chains_on_the_image_example(tmp_path):
    ok = _b2ff(tmp_path, "collect-labels", "--policy", POLICY, "--suites", "Object", "--n", "3")
    assert ok.returncode == 0, ok.stderr[-3000:]
    (labels,) = (tmp_path / "runs/labels/train").glob("oracle_Object_train.hdf5")
    with h5py.File(labels, "r") as f:
        assert len(f) == 3 and {f[k].attrs["policy"] for k in f} == {POLICY}  # --policy is in the label file
    # 3 init states: 2-fold CV with one held out (this seed's split of these three keys; more labels need none)
    sel = ("--folds", "2", "--holdout", "0.2", "--seed", "2", "--learners", "constant", "logistic(l2=10)")
    ok = _b2ff(tmp_path, "select-selector", *sel)
    assert ok.returncode == 0, ok.stderr[-3000:]
    out = tmp_path / "runs/selector_select"
    for rule in ("b2ff", "b2ff-abstain"):
        meta = json.loads((out / rule / "config.json").read_text())
        assert meta["lineage"]["policy"] == {"Object": [POLICY]}
    board = ("--policy", POLICY, "--suites", "Object", "--n", "1", "--qualitative", "0")
    ok = _b2ff(tmp_path, "leaderboard", *board, "--rules", "no-fix", "b2ff", "b2ff-abstain")
    assert ok.returncode == 0, ok.stderr[-3000:]
    rows = [json.loads(x) for x in (tmp_path / "runs/leaderboard/episodes.jsonl").read_text().splitlines()]
    assert {r["rule"] for r in rows} == {"no-fix", "b2ff", "b2ff-abstain"}
    from b2ff_policy.selector.rule import selector_sha

    for r in rows:
        if r["rule"] != "no-fix":  # the leaderboard took select-selector's output by default
            assert r["selector_sha"] == selector_sha(out / r["rule"])
    # the reference policy is refused these selectors, both policies named, before any episode
    bad = _b2ff(tmp_path, "leaderboard", "--suites", "Object", "--n", "1", "--rules", "b2ff", "--selector", str(out))
    assert bad.returncode != 0
    assert f"made for policy '{POLICY}'" in bad.stderr and "not for this one ('reference'" in bad.stderr
