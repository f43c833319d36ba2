"""Reference foresight policy: features, the debug training preset end to end, save/load equality."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("torch")

from b2ff_policy.checker import check_foresight_policy  # noqa: E402
from b2ff_policy.reference.features import FeatureSpec, quat_xyzw_to_rot6  # noqa: E402
from b2ff_policy.reference.train import TrainConfig, suite_layout, train_policy  # noqa: E402


def test_rot6_of_identity_and_a_yaw():
    np.testing.assert_allclose(quat_xyzw_to_rot6([0, 0, 0, 1]), [1, 0, 0, 0, 1, 0], atol=1e-7)
    s = np.sin(np.pi / 4)
    np.testing.assert_allclose(quat_xyzw_to_rot6([0, 0, s, s]), [0, 1, 0, -1, 0, 0], atol=1e-6)  # 90 deg yaw


def test_features_relative_positions_and_padding():
    spec = FeatureSpec(n_slots=3, n_joints=2)
    state = np.zeros(16, np.float32)
    state[:3] = [0.1, 0.2, 1.0]
    state[6] = 1.0
    obj = np.array([0.3, 0.2, 0.9, 0, 0, 0, 1, -0.5], np.float32)  # one object, one joint
    x = spec(state, obj, 1, 1)[0]
    assert x.shape == (spec.dim,) == (11 + 36 + 2,)
    np.testing.assert_allclose(x[11:14], [0.3, 0.2, 0.9])
    np.testing.assert_allclose(x[14:17], [0.2, 0.0, -0.1], atol=1e-6)  # object - eef
    assert not x[23:47].any()  # empty slots stay zero
    assert x[47] == pytest.approx(-0.5) and x[48] == 0.0
    with pytest.raises(ValueError, match="4 objects"):
        spec(state, np.zeros(28, np.float32), 4, 0)


def _fake_suite_file(path, n_tasks=2, demos=3, T=40):
    """A robomimic-like Object suite file with smooth synthetic motions (no MuJoCo)."""
    import h5py

    rng = np.random.default_rng(0)
    with h5py.File(path, "w") as f:
        g = f.create_group("data")
        for t in range(n_tasks):
            for d in range(demos):
                k = g.create_group(f"demo_{t:02d}_{d:02d}_0")
                s = np.zeros((T, 16), np.float32)
                s[:, :3] = np.linspace([0, 0, 1], [0.2 * (t + 1), 0.1, 0.9], T) + rng.normal(0, 1e-3, (T, 3))
                s[:, 6] = 1.0
                o = np.zeros((T, 49), np.float32)
                o[:, :3] = [0.2 * (t + 1), 0.1, 0.9]
                o[:, 6::7] = 1.0
                a = np.zeros((T, 7), np.float32)
                a[:, :3] = np.clip(np.diff(s[:, :3], axis=0, append=s[-1:, :3]) * 50, -1, 1)
                a[:, 6] = np.where(np.arange(T) > T // 2, 1.0, -1.0)
                k.create_dataset("obs/state", data=s)
                k.create_dataset("obs/object_state", data=o)
                k.create_dataset("actions", data=a)
                k.attrs["task_id"] = t
                _, _, instr = suite_layout("Object")
                k.attrs["instruction"] = instr[t]


def _one_obs() -> dict:
    """One observation of the synthetic Object layout: eef near the start, one object."""
    s = np.zeros(16, np.float32)
    s[:3], s[6] = [0.05, 0.0, 1.0], 1.0
    o = np.zeros(49, np.float32)
    o[:3] = [0.2, 0.1, 0.9]
    return {"state": s, "object_state": o}


def test_debug_preset_trains_saves_and_loads_exactly(tmp_path):
    from b2ff_policy.reference.policy import ReferencePolicy

    _fake_suite_file(tmp_path / "Object.hdf5")
    out = train_policy(TrainConfig(suite="Object", preset="debug", demos=tmp_path, out=tmp_path / "ckpt"))
    meta = json.loads((out / "config.json").read_text())
    assert meta["format"] == "b2ff-reference-policy/1" and meta["data"]["demos"] == 6
    assert not list(out.glob("*.pt")) and not list(out.glob("*.pkl"))  # safetensors + JSON only
    _, _, instr = suite_layout("Object")
    obs = []
    for k in range(2):
        s = np.zeros(16, np.float32)
        s[:3] = [0.05 * k, 0.0, 1.0]
        s[6] = 1.0
        o = np.zeros(49, np.float32)
        o[:3] = [0.2, 0.1, 0.9]
        obs.append({"state": s, "object_state": o})
    a, b = ReferencePolicy.load(out), ReferencePolicy.load(out)
    report = check_foresight_policy(a, obs, instr[0])
    assert report["chunk_length"] == 10 and report["feature_dim"] == a.spec.dim
    for p in (a, b):
        p.reset(instr[0])
    va, ca = a.predict(obs[1])
    vb, cb = b.predict(obs[1])
    assert va.equals(vb) and np.array_equal(ca, cb)  # save/load: exactly equal outputs
    # a second training run with the same seed gives the same weights
    out2 = train_policy(TrainConfig(suite="Object", preset="debug", demos=tmp_path, out=tmp_path / "ckpt2"))
    assert (out / "model.safetensors").read_bytes() == (out2 / "model.safetensors").read_bytes()


def test_goal_noise_trains_on_perturbed_goals_and_zero_is_the_plain_recipe(tmp_path):
    from safetensors.torch import load_file

    _fake_suite_file(tmp_path / "Object.hdf5")
    plain = train_policy(TrainConfig(suite="Object", preset="debug", demos=tmp_path, out=tmp_path / "plain"))
    zero = train_policy(
        TrainConfig(suite="Object", preset="debug", demos=tmp_path, out=tmp_path / "zero", goal_noise=0.0)
    )
    noisy = train_policy(
        TrainConfig(suite="Object", preset="debug", demos=tmp_path, out=tmp_path / "noisy", goal_noise=0.5)
    )
    assert (plain / "model.safetensors").read_bytes() == (zero / "model.safetensors").read_bytes()
    wp, wn = load_file(str(plain / "model.safetensors")), load_file(str(noisy / "model.safetensors"))
    changed = {n for n in wp if not np.array_equal(wp[n].numpy(), wn[n].numpy())}
    assert "action.0.weight" in changed  # the action head reads the goal (the task embedding is shared)
    assert json.loads((noisy / "config.json").read_text())["train"]["goal_noise"] == 0.5
    with pytest.raises(ValueError, match="goal_noise"):
        TrainConfig(goal_noise=-1.0).resolved()


def test_init_fine_tunes_from_a_checkpoint_and_refuses_another_architecture(tmp_path):
    from safetensors.torch import load_file

    _fake_suite_file(tmp_path / "Object.hdf5")
    base = train_policy(TrainConfig(suite="Object", preset="debug", demos=tmp_path, out=tmp_path / "base", members=2))
    tuned = train_policy(
        TrainConfig(
            suite="Object", preset="debug", demos=tmp_path, out=tmp_path / "tuned", members=2, init=base, lr=1e-9
        )
    )
    wb, wt = load_file(str(base / "model.safetensors")), load_file(str(tuned / "model.safetensors"))
    assert wb.keys() == wt.keys()
    assert all(np.allclose(wb[n].numpy(), wt[n].numpy(), atol=1e-6) for n in wb)  # lr ~ 0: the start is kept
    meta = json.loads((tuned / "config.json").read_text())
    assert meta["init_fingerprint"] and meta["train"]["init"] == str(base)
    with pytest.raises(ValueError, match="another architecture.*members"):
        train_policy(TrainConfig(suite="Object", preset="debug", demos=tmp_path, out=tmp_path / "x", init=base))


def test_ensemble_members_average_and_member_zero_is_the_single_checkpoint(tmp_path):
    import torch
    from safetensors.torch import load_file

    from b2ff_policy.reference.policy import ReferencePolicy

    _fake_suite_file(tmp_path / "Object.hdf5")
    one = train_policy(TrainConfig(suite="Object", preset="debug", demos=tmp_path, out=tmp_path / "one"))
    three = train_policy(TrainConfig(suite="Object", preset="debug", demos=tmp_path, out=tmp_path / "three", members=3))
    meta = json.loads((three / "config.json").read_text())
    assert meta["model"]["members"] == 3 and len(meta["member_final_losses"]) == 3
    w1, w3 = load_file(str(one / "model.safetensors")), load_file(str(three / "model.safetensors"))
    assert set(w3) == {f"members.{k}.{n}" for k in range(3) for n in w1}
    assert all(torch.equal(w1[n], w3[f"members.0.{n}"]) for n in w1)  # member 0: seed 0, as if alone
    assert not torch.equal(w3["members.0.action.0.weight"], w3["members.1.action.0.weight"])  # other seeds
    _, _, instr = suite_layout("Object")
    obs = _one_obs()
    s, o = obs["state"], obs["object_state"]
    ens = ReferencePolicy.load(three)
    check_foresight_policy(ens, [obs, {"state": s * 0.5, "object_state": o}], instr[0])
    ens.reset(instr[0])
    v, chunk = ens.predict(obs)
    x = torch.from_numpy(ens.features(obs))[None]
    task = torch.tensor([0])
    with torch.no_grad():
        fut = torch.stack([m.future(x, task) for m in ens.net.members]).mean(0)
        act = torch.stack([m.actions(x, fut, task) for m in ens.net.members]).mean(0)
    assert np.allclose(v.payload, fut[0].numpy(), atol=1e-6)
    assert np.allclose(chunk, np.clip(act[0].numpy(), -1, 1), atol=1e-6)
    with pytest.raises(ValueError, match="members"):
        TrainConfig(suite="Object", members=0).resolved()


def test_unknown_instruction_names_the_closest(tmp_path):
    from b2ff_policy.reference.policy import ReferencePolicy

    _fake_suite_file(tmp_path / "Object.hdf5", n_tasks=1, demos=1)
    out = train_policy(TrainConfig(suite="Object", preset="debug", demos=tmp_path, out=tmp_path / "c"))
    p = ReferencePolicy.load(out)
    with pytest.raises(ValueError, match="closest: 'pick up the alphabet soup"):
        p.reset("pick up the alphabet soup and place it in the bin")
    with pytest.raises(RuntimeError, match="reset"):
        p.features({"state": np.zeros(16), "object_state": np.zeros(49)})


def test_missing_demo_file_says_how_to_make_it(tmp_path):
    with pytest.raises(FileNotFoundError, match="b2ff collect-demos"):
        train_policy(TrainConfig(suite="Object", preset="debug", demos=tmp_path, out=tmp_path / "c"))


def test_features_to_pose_inverts_features():
    from scipy.spatial.transform import Rotation

    spec = FeatureSpec(n_slots=3, n_joints=2)
    rng = np.random.default_rng(1)
    state = np.zeros(16, np.float32)
    state[:3], state[3:7], state[7:9] = [0.1, -0.2, 1.1], Rotation.random(random_state=2).as_quat(), [0.03, -0.03]
    state[9:16] = rng.normal(size=7)
    obj = np.concatenate([[0.4, 0.1, 0.9], Rotation.random(random_state=3).as_quat(), [0.25]]).astype(np.float32)
    s2, o2 = spec.to_pose(spec(state, obj, 1, 1)[0], 1, 1, state[9:16])
    np.testing.assert_allclose(s2[[0, 1, 2, 7, 8]], state[[0, 1, 2, 7, 8]], atol=1e-6)
    np.testing.assert_allclose(s2[9:], state[9:], atol=1e-6)
    np.testing.assert_allclose(o2[:3], obj[:3], atol=1e-6)
    np.testing.assert_allclose(o2[7], obj[7], atol=1e-6)
    for q, q2 in ((state[3:7], s2[3:7]), (obj[3:7], o2[3:7])):  # same rotation (q and -q are one)
        assert abs(float(np.dot(q, q2))) == pytest.approx(1.0, abs=1e-5)


def test_relative_action_features_ignore_a_common_translation():
    import torch

    from b2ff_policy.reference.features import action_feature_mask
    from b2ff_policy.reference.model import ForesightNet, ModelConfig

    spec = FeatureSpec(n_slots=2, n_joints=1)
    m = action_feature_mask(spec.dim, 2, "relative")
    assert not m[0:3].any() and not m[11:14].any() and m[14:17].all() and not m[23:26].any()
    assert not action_feature_mask(spec.dim, 2, "absolute")[14:17].any()
    assert action_feature_mask(spec.dim, 2, "both").all()
    with pytest.raises(ValueError, match="one of both"):
        action_feature_mask(spec.dim, 2, "polar")
    state = np.zeros(16, np.float32)
    state[:3], state[6] = [0.1, 0.0, 1.0], 1.0
    obj = np.array([0.3, 0.1, 0.9, 0, 0, 0, 1, 0.5, 0.2, 0.9, 0, 0, 0, 1, 0.1], np.float32)
    shift = np.array([0.07, -0.05, 0.02], np.float32)
    s2, o2 = state.copy(), obj.copy()
    s2[:3] += shift
    o2[0:3] += shift
    o2[7:10] += shift
    x1, x2 = spec(state, obj, 2, 1), spec(s2, o2, 2, 1)
    task = torch.tensor([0])
    for mode, same in (("relative", True), ("both", False), ("absolute", False)):
        torch.manual_seed(0)
        net = ForesightNet(ModelConfig(feature_dim=spec.dim, n_slots=2, action_features=mode, hidden=16, depth=1))
        with torch.no_grad():
            a1 = net.actions(torch.from_numpy(x1), torch.from_numpy(x1 + 0.01), task)
            a2 = net.actions(torch.from_numpy(x2), torch.from_numpy(x2 + 0.01), task)
        assert torch.allclose(a1, a2, atol=1e-6) == same, mode


def test_translation_augmentation_moves_world_xy_only(tmp_path):
    from b2ff_policy.reference.data import load_suite_demos
    from b2ff_policy.reference.features import world_xy_masks

    _fake_suite_file(tmp_path / "Object.hdf5")
    spec, counts, _ = suite_layout("Object")
    data = load_suite_demos(tmp_path / "Object.hdf5", spec, counts)
    masks = np.stack([world_xy_masks(spec, 1) for _ in range(2)])  # the fake demos hold one object
    plain = data.sample(np.random.default_rng(3), 64, 10, 1)
    moved = data.sample(np.random.default_rng(3), 64, 10, 1, shift_xy=0.05, xy_masks=masks)
    np.testing.assert_array_equal(plain["actions"], moved["actions"])
    d = moved["x"] - plain["x"]
    assert np.abs(d[:, 0:2]).max() > 0.01 and np.abs(d).max() <= 0.05 + 1e-6
    for key in ("x", "next", "goal"):  # one offset per sample, shared by the three and by eef / object
        dk = moved[key] - plain[key]
        np.testing.assert_allclose(dk[:, 0:2], d[:, 0:2], atol=1e-6)
        np.testing.assert_allclose(dk[:, 11:13], d[:, 0:2], atol=1e-6)
        others = np.delete(dk, [0, 1, 11, 12], axis=1)
        assert np.abs(others).max() < 1e-6  # z, rotations, object - eef offsets, padded slots unchanged
    with pytest.raises(ValueError, match="shift_xy must be"):
        TrainConfig(shift_xy=-1.0).resolved()


def test_lookahead_aims_the_action_head_further_along_the_familiar_future(tmp_path):
    from b2ff_policy.policies import fingerprint, make_policy
    from b2ff_policy.protocol import Milestone

    _fake_suite_file(tmp_path / "Object.hdf5")
    k1 = train_policy(TrainConfig(suite="Object", preset="debug", demos=tmp_path, out=tmp_path / "k1"))
    k3 = train_policy(TrainConfig(suite="Object", preset="debug", demos=tmp_path, out=tmp_path / "k3", hindsight_k=3))
    with pytest.raises(ValueError, match="hindsight-k 2"):
        make_policy("reference,lookahead=2", "Object", checkpoint=str(k1))
    _, _, instr = suite_layout("Object")
    obs = _one_obs()
    s, o = obs["state"], obs["object_state"]
    base = make_policy("reference", "Object", checkpoint=str(k3))
    one = make_policy("reference,lookahead=1", "Object", checkpoint=str(k3))
    three = make_policy("reference,lookahead=3", "Object", checkpoint=str(k3))
    assert type(one) is type(base) and fingerprint(one) == fingerprint(base)  # S = 1 is the plain policy
    assert fingerprint(three)["sha"] != fingerprint(base)["sha"] and fingerprint(three)["lookahead"] == 3
    moved = {"state": s + np.float32(0.05) * (np.arange(16) == 0), "object_state": o}
    check_foresight_policy(three, [obs, moved], instr[0])
    for p in (base, three):
        p.reset(instr[0])
    v = base.imagine(base.milestone_from_obs(obs))
    g = base.imagine(base.imagine(v))  # two chunks beyond the subgoal
    np.testing.assert_array_equal(three.act(obs, v), base.act(obs, g))  # a held milestone: aims beyond it
    mv, chunk = three.predict(obs)
    assert mv.equals(Milestone(payload=v.payload))  # the milestone (and so the bank) is unchanged
    np.testing.assert_array_equal(chunk, base.act(obs, g))
    assert three.imagine(v).equals(base.imagine(v))


def test_task_centric_action_head_reads_only_the_tasks_objects(tmp_path):
    """action_features="task" (issue 39, lever 1): trains, loads through the `reference` spec, and its
    actions ignore world-frame positions and other objects but follow the target's offset to the eef."""
    from b2ff_policy.policies import fingerprint, make_policy
    from b2ff_policy.reference.task_centric import TaskCentricPolicy, suite_task_slots, task_mask, task_slots

    assert task_slots(["soup_1", "basket_1", "milk_1"], [["in", "soup_1", "basket_1_contain_region"]]) == (0, 1)
    assert task_slots(["bowl_1"], [["open", "wooden_cabinet_1_top_region"]]) == (-1, -1)  # a fixture: none
    assert set(suite_task_slots("Object", 10)) == {(0, 1)}
    spec = FeatureSpec(n_slots=3, n_joints=1)
    m = task_mask(spec.dim, 3, (0, 2))
    assert not m[0:3].any() and m[3:11].all()  # no eef position; rotation and gripper
    assert not m[11:14].any() and m[14:23].all()  # slot 0: offset and rotation, not its world position
    assert not m[23:35].any() and m[38:47].all() and m[47] == 1  # slot 1 dropped, slot 2 kept, joints kept
    _fake_suite_file(tmp_path / "Object.hdf5")
    out = train_policy(
        TrainConfig(suite="Object", preset="debug", demos=tmp_path, out=tmp_path / "task", action_features="task")
    )
    meta = json.loads((out / "config.json").read_text())
    assert meta["model"]["action_features"] == "task" and len(meta["model"]["task_slots"]) == 10
    p = make_policy("reference", "Object", checkpoint=str(out))
    assert isinstance(p, TaskCentricPolicy)
    base = make_policy("reference", "Object")
    assert fingerprint(p)["code"] != fingerprint(base)["code"]
    _, _, instr = suite_layout("Object")
    p.reset(instr[0])
    obs = _one_obs()
    v = p.predict(obs)[0]
    moved = {k: x.copy() for k, x in obs.items()}
    moved["state"][:3] += 0.05  # the eef and every object move together: no offset changes
    moved["object_state"][0:3] += 0.05  # the target (slot 0)
    moved["object_state"][7:10] += 0.05  # its goal, the basket (slot 1)
    moved["object_state"][14:17] += 0.3  # slot 2 (not the task's): dropped
    shift = np.zeros_like(v.payload)
    shift[[0, 1, 2, 11, 12, 13, 23, 24, 25]] = 0.05  # the milestone moves with the scene
    shift[35:38] = 0.3
    from b2ff_policy.protocol import Milestone

    a0 = p.act(obs, v)
    np.testing.assert_allclose(p.act(moved, Milestone(payload=v.payload + shift)), a0, atol=1e-5)
    moved["object_state"][:3] += 0.1  # the target moves relative to the eef: the actions change
    assert not np.allclose(p.act(moved, Milestone(payload=v.payload + shift)), a0, atol=1e-4)
    with pytest.raises(ValueError, match="one net from scratch"):
        TrainConfig(action_features="task", members=2).resolved()


def test_familiar_goals_keep_goals_near_nominal_states_and_train(tmp_path):
    """--familiar-goals (issue 39, lever 4): a noisy demo's rows count as goals only within tau (the 90th
    percentile of nominal one-chunk displacements) of a nominal row of the same task."""
    from b2ff_policy.reference.data import DemoArrays, familiar_rows

    T, L = 30, 5
    line = np.linspace(0, 1, T)[:, None] * np.ones((1, 4))
    x = np.concatenate([line, line + 0.01, line + 5.0]).astype(np.float32)  # nominal, near, far
    n = len(x)
    starts = np.repeat([0, T, 2 * T], T)
    data = DemoArrays(
        x=x,
        actions=np.zeros((n, 7), np.float32),
        task=np.zeros(n, np.int64),
        start=starts,
        end=starts + T,
        instructions={0: "t"},
        n_demos=3,
        nominal=np.arange(n) < T,
    )
    fam, tau = familiar_rows(data, np.ones(4), L)
    assert tau == pytest.approx(2 * 5 / 29, rel=1e-5)  # |x_{t+5} - x_t| on the line: 5 steps of 1/29, 4 features
    assert fam[:T].all() and fam[T : 2 * T].all() and not fam[2 * T :].any()
    rng = np.random.default_rng(0)
    assert "weight" not in data.sample(rng, 8, L, 1)  # the default path: no weights
    data.familiar = fam
    b = data.sample(np.random.default_rng(0), 64, L, 1)
    goal_far = b["goal"][:, 0] > 4
    assert goal_far.any() and (b["weight"][goal_far] == 0).all() and (b["weight"][~goal_far] == 1).all()
    _fake_suite_file(tmp_path / "Object.hdf5")
    out = train_policy(
        TrainConfig(suite="Object", preset="debug", demos=tmp_path, out=tmp_path / "fam", familiar_goals=True)
    )
    meta = json.loads((out / "config.json").read_text())
    assert meta["familiar_goals"]["rows_familiar"] == 1.0  # the fake demos are all clean
    with pytest.raises(ValueError, match="familiar_quantile"):
        TrainConfig(familiar_quantile=0.0).resolved()


def test_sd_floor_bounds_the_normalisation_and_zero_is_the_plain_recipe(tmp_path):
    from safetensors.torch import load_file

    _fake_suite_file(tmp_path / "Object.hdf5")
    plain = train_policy(TrainConfig(suite="Object", preset="debug", demos=tmp_path, out=tmp_path / "plain"))
    zero = train_policy(TrainConfig(suite="Object", preset="debug", demos=tmp_path, out=tmp_path / "z", sd_floor=0.0))
    floor = train_policy(TrainConfig(suite="Object", preset="debug", demos=tmp_path, out=tmp_path / "f", sd_floor=0.05))
    assert (plain / "model.safetensors").read_bytes() == (zero / "model.safetensors").read_bytes()
    sd_plain, sd_floor = (
        load_file(str(plain / "model.safetensors"))["sd"],
        load_file(str(floor / "model.safetensors"))["sd"],
    )
    assert float(sd_plain.min()) < 0.05 and float(sd_floor.min()) >= 0.05
    keep = sd_plain >= 0.05
    assert np.array_equal(sd_plain[keep].numpy(), sd_floor[keep].numpy())
    with pytest.raises(ValueError, match="sd_floor"):
        TrainConfig(sd_floor=-1.0).resolved()
