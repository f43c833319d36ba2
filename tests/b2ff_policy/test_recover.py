"""The RL recovery envs (``B2FFLibero-<Suite>-Recover-v0``) and the residual policy, on the fake env (fast), and
once on real LIBERO (slow): a reset is the harness's recovery entry, a zero residual is the base's no-fix."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from fake_policies import DeterministicFake, FakeInjectEnv, fake_instance

from b2ff_policy.harness import EvalConfig, run_instance
from b2ff_policy.rl.recover import RecoverEnv
from b2ff_policy.rl.residual import Actor, ResidualPolicy, apply_residual, residual_obs
from b2ff_policy.rollout import EpisodeHooks, run_episode, start_episode


def _recover(tmp_path=None, goal=0.8, **kw):
    insts = [fake_instance(i) for i in range(3)]
    cache = None if tmp_path is None else str(tmp_path / "entries")
    return RecoverEnv(
        "Object", instances=insts, env=FakeInjectEnv(goal=goal), policy=DeterministicFake(), entry_cache=cache, **kw
    )


class _PauseAtEntry(EpisodeHooks):
    """Stop where the controlled trigger would fire: the first decision point after the injection."""

    def pause(self, obs, info):
        return info.get("recovery_entry") is not None and info["episode_sim_steps"] >= 5 * info["recovery_entry"]


def _nominal_to_entry(inst):
    """The entry as a plain nominal episode reaches it, without the harness."""
    env, pol = FakeInjectEnv(goal=0.8), DeterministicFake()
    from b2ff_policy.protocol import NominalPolicy

    nominal = NominalPolicy(pol)
    obs, info = start_episode(env, nominal, {}, seed=0)
    ep = run_episode(env, nominal, obs, info, hooks=_PauseAtEntry())
    assert ep.paused
    return env.snapshot(), ep.obs, ep.info


@pytest.mark.parametrize("cached", [False, True])
def test_a_reset_is_the_recovery_entry_state_observation_and_step(tmp_path, cached):
    env = _recover(tmp_path if cached else None)
    for _ in range(2 if cached else 1):  # with the cache: the second reset comes from the stored entry
        obs, info = env.reset(seed=0, options={"instance": "fake-001"})
        snap, o_f, info_f = _nominal_to_entry(fake_instance(1))
        t, s, injected = env.env.snapshot()
        assert (t, injected) == (snap[0], snap[2]) and np.array_equal(s, snap[1])
        assert info["step"] == info_f["episode_sim_steps"] == t and info["recovery_entry"] == info_f["recovery_entry"]
        m, chunk = DeterministicFake().predict(o_f)
        assert np.array_equal(obs, residual_obs(o_f, chunk, m)) and env.observation_space.contains(obs)
    if cached:
        assert list((tmp_path / "entries").glob("*.npz"))  # the entry was stored and read back


def test_a_zero_residual_is_the_base_no_fix_row_and_a_push_changes_it():
    inst = fake_instance(0)
    board = run_instance(FakeInjectEnv(goal=0.8), DeterministicFake(), inst, EvalConfig(rules=("no-fix",)))[0]
    env = _recover()

    def episode(action):
        env.reset(seed=0, options={"instance": inst["id"]})
        n, done = 0, False
        while not done:
            obs, reward, term, trunc, info = env.step(action)
            n, done = n + 1, term or trunc
        return info["row"], reward, n, env.env.snapshot()

    row, reward, n, (t, s, _) = episode(np.zeros(4, np.float32))
    for k in ("success", "sim_steps", "injected", "f", "type", "bin", "instance", "modes"):
        assert row[k] == board[k], k
    assert row["rule"] == "residual" and reward == float(board["success"]) == 0.0  # no-fix misses this goal
    pushed, reward, _, (_, s2, _) = episode(np.array([1.0, 0, 0, 0], np.float32))
    assert pushed["success"] and reward == 1.0 and s2[0] > s[0]  # +x pushes the fake state to its goal


def test_reset_options_pick_type_and_list_uninjected_instances():
    env = _recover()
    _, info = env.reset(seed=3, options={"type": "object_xy"})
    assert info["instance"].startswith("fake-")
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(options={"colour": 1})
    with pytest.raises(ValueError, match="no Object train instance left"):
        env.reset(options={"type": "gripper_xy"})
    late = RecoverEnv(  # the failure comes after the horizon: never injected, listed, never drawn
        "Object",
        instances=[fake_instance(0)],
        env=FakeInjectEnv(inject_step=200, horizon=50),
        policy=DeterministicFake(),
    )
    with pytest.raises(ValueError, match="not injected"):
        late.reset(options={"instance": "fake-000"})
    assert late.uninjected == ["fake-000"]


def test_potential_shaping_is_off_by_default_and_telescopes_when_on():
    plain, shaped = _recover(goal=0.5), _recover(goal=0.5, shaping=1.0, gamma=1.0)  # no-fix reaches this goal
    total = {}
    for name, env in (("plain", plain), ("shaped", shaped)):
        env.reset(seed=0, options={"instance": "fake-000"})
        rewards, done = [], False
        while not done:
            _, r, term, trunc, info = env.step(np.zeros(4, np.float32))
            rewards.append(r)
            done = term or trunc
        total[name] = rewards
    assert total["plain"][:-1] == [0.0] * (len(total["plain"]) - 1) and total["plain"][-1] == 1.0
    assert any(r != 0.0 for r in total["shaped"][:-1])
    # gamma = 1: the shaping terms sum to Phi(terminal) - Phi(s_0) = -Phi(s_0), whatever happened between
    env = _recover(goal=0.5, shaping=1.0, gamma=1.0)
    env.reset(seed=0, options={"instance": "fake-000"})
    assert sum(total["shaped"]) - 1.0 == pytest.approx(-env._phi(env._next[1]), abs=1e-5)


def test_the_env_passes_gymnasium_and_sb3_checkers():
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check

    check_env(_recover(), skip_render_check=True)
    sb3_check(_recover(), warn=True)


def _fake_recover_env():
    return _recover()


def test_the_env_runs_in_sb3_subproc_vec_env():
    from stable_baselines3.common.vec_env import SubprocVecEnv

    vec = SubprocVecEnv([_fake_recover_env, _fake_recover_env], start_method="spawn")
    try:
        obs = vec.reset()
        assert obs.shape == (2, _recover().observation_space.shape[0])
        rows = []
        for _ in range(30):  # past an episode's end: the vec env resets it and keeps the row in the info
            obs, rewards, dones, infos = vec.step(np.zeros((2, 4), np.float32))
            rows += [i["row"] for i, d in zip(infos, dones, strict=True) if d]
            assert all("budget_sim_steps" in i for i in infos)
        assert len(rows) >= 2 and {r["rule"] for r in rows} == {"residual"}
    finally:
        vec.close()


def test_apply_residual_scales_xyz_and_gripper_and_leaves_a_zero_residual_alone():
    chunk = np.full((5, 7), -0.0, np.float32)
    assert apply_residual(chunk, np.zeros(4), 0.2) is chunk
    out = apply_residual(chunk, np.array([1, -1, 0.5, 1]), 0.2)
    assert np.allclose(out[:, :3], [0.2, -0.2, 0.1]) and np.allclose(out[:, 6], 0.2) and np.all(out[:, 3:6] == 0)
    assert apply_residual(np.ones((5, 7), np.float32), np.ones(4), 0.5).max() == 1.0  # clipped


def test_residual_policy_zero_equals_the_base_and_random_is_deterministic_per_observation():
    inst = fake_instance(0)
    cfg = EvalConfig(rules=("no-fix", "fixed-current"))
    base = run_instance(FakeInjectEnv(goal=0.8), DeterministicFake(), inst, cfg)
    zero = run_instance(FakeInjectEnv(goal=0.8), ResidualPolicy(DeterministicFake(), "zero", 0.2), inst, cfg)
    for a, b in zip(base, zero, strict=True):
        assert (a["success"], a["sim_steps"], a["modes"]) == (b["success"], b["sim_steps"], b["modes"])
    rnd = ResidualPolicy(DeterministicFake(), "random", 0.5, seed=1)
    o = {"state": np.arange(16, dtype=np.float32)}
    assert np.array_equal(rnd.predict_recovering(o)[1], rnd.predict_recovering(o)[1])
    assert not np.array_equal(rnd.predict_recovering(o)[1], DeterministicFake().predict(o)[1])
    # before the trigger the residual policy is its base: only the rows' recovery part may differ
    runs = [
        run_instance(FakeInjectEnv(goal=0.8), ResidualPolicy(DeterministicFake(), "random", 0.5, seed=s), inst, cfg)[0]
        for s in (1, 2)
    ]
    assert runs[0]["f"] == runs[1]["f"] == base[0]["f"]
    fp = [ResidualPolicy(DeterministicFake(), k, 0.2).fingerprint() for k in ("zero", "random")]
    assert fp[0] != fp[1] and fp[0]["base"]["class"].endswith("DeterministicFake")


def test_a_short_sac_learn_exports_an_actor_that_the_policy_loads_without_sb3(tmp_path):
    from stable_baselines3 import SAC

    from b2ff_policy.rl.residual import actor_from_sb3

    env = _recover()
    model = SAC(
        "MlpPolicy", env, learning_starts=8, batch_size=8, buffer_size=200, seed=0, policy_kwargs={"net_arch": [16, 16]}
    )
    model.learn(24)
    actor = actor_from_sb3(model, {"base": "fake", "suite": "Object", "scale": 0.2})
    path = actor.save(tmp_path / "actor")
    loaded = Actor.load(path)
    obs, _ = env.reset(seed=0, options={"instance": "fake-000"})
    want, _ = model.predict(obs, deterministic=True)
    assert np.allclose(loaded(obs), want, atol=1e-5) and loaded.sha() == actor.sha()
    pol = ResidualPolicy(DeterministicFake(), "learned", 0.2, loaded)
    row = run_instance(FakeInjectEnv(goal=0.8), pol, fake_instance(0), EvalConfig(rules=("no-fix",)))[0]
    assert row["injected"] and "actor" in pol.fingerprint()
    assert not list(tmp_path.rglob("*.pkl")) and not list(tmp_path.rglob("*.zip"))
    with pytest.raises(ValueError, match="reads 4"):  # the wrong observation: a clear error
        Actor(
            [
                (np.zeros((2, 4), np.float32), np.zeros(2, np.float32)),
                (np.zeros((4, 2), np.float32), np.zeros(4, np.float32)),
            ],
            {},
        )(np.zeros(3))


def test_a_saved_sac_state_loads_back_weights_moments_buffer_and_counters(tmp_path):
    import torch
    from stable_baselines3 import SAC

    from b2ff_policy.rl import state

    small = {"learning_starts": 8, "batch_size": 8, "buffer_size": 100, "policy_kwargs": {"net_arch": [8]}}
    model = SAC("MlpPolicy", _recover(), seed=0, **small)
    model.learn(20)
    meta = {"config": {"x": 1}, "budget": 5}
    state.save(model, tmp_path / "s", meta, {"sim_steps": 7}, [{"env_steps": 0}])
    fresh = SAC("MlpPolicy", _recover(), seed=1, **small)
    counters, curve = state.load(fresh, tmp_path / "s", meta)
    assert counters == {"sim_steps": 7} and curve == [{"env_steps": 0}] and fresh.num_timesteps == 20
    for (k, a), b in zip(model.policy.state_dict().items(), fresh.policy.state_dict().values(), strict=True):
        assert torch.equal(a, b), k
    sa, sb = model.critic.optimizer.state_dict(), fresh.critic.optimizer.state_dict()
    assert all(torch.equal(sa["state"][i]["exp_avg"], sb["state"][i]["exp_avg"]) for i in sa["state"])
    assert np.array_equal(model.replay_buffer.observations, fresh.replay_buffer.observations)
    assert torch.equal(model.log_ent_coef.detach(), fresh.log_ent_coef.detach())
    with pytest.raises(ValueError, match="other settings"):
        state.load(fresh, tmp_path / "s", {"config": {"x": 2}, "budget": 5})
    assert not list((tmp_path / "s").glob("*.pkl")) and not list((tmp_path / "s").glob("*.zip"))


def test_the_train_residual_split_holds_out_whole_init_states():
    from b2ff_gym.instances import load_instances
    from b2ff_policy.rl.train import split_by_init_state

    insts = load_instances("Object", "train")
    fit, held = split_by_init_state(insts, 0.2, 0)
    groups = lambda xs: {(i["task_id"], i["init_state_id"]) for i in xs}  # noqa: E731
    assert not groups(fit) & groups(held) and len(fit) + len(held) == len(insts)
    assert 0.1 < len(groups(held)) / len(groups(insts)) < 0.3 and split_by_init_state(insts, 0.2, 0)[1] == held


def test_the_recover_ids_are_registered_for_every_suite_without_importing_the_method():
    import subprocess
    import sys

    code = (
        "import sys, gymnasium as gym, b2ff_gym;"
        "assert all(i in gym.registry for i in b2ff_gym.RECOVER_IDS), b2ff_gym.RECOVER_IDS;"
        "assert not any(m.startswith(('b2ff_policy', 'torch')) for m in sys.modules), 'imported the method side'"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.mark.slow
@pytest.mark.ci_slow  # ~30 s: one real entry and its continuation, twice
def test_real_object_recover_env_starts_at_the_harness_entry_and_a_zero_residual_is_no_fix(tmp_path):
    import gymnasium as gym

    import b2ff_gym  # noqa: F401
    from b2ff_gym.instances import load_instances
    from b2ff_policy.policies import make_policy

    inst = next(i for i in load_instances("Object", "train") if i["failure"]["type"] == "object_xy")
    env = gym.make("B2FFLibero-Object-Recover-v0", entry_cache=str(tmp_path / "e")).unwrapped
    obs, info = env.reset(seed=0, options={"instance": inst["id"]})
    assert info["recovery_entry"] is not None and env.observation_space.contains(obs)
    done = False
    while not done:
        _, _, term, trunc, step_info = env.step(np.zeros(4, np.float32))
        done = term or trunc
    row = step_info["row"]
    from b2ff_gym.env import B2FFLiberoEnv
    from b2ff_policy.protocol import env_kwargs

    pol = make_policy("reference", "Object")
    board_env = B2FFLiberoEnv("Object", inject=True, task_cache=2, **env_kwargs(pol))
    board = run_instance(board_env, pol, inst, dataclasses.replace(EvalConfig(rules=("no-fix",)), entry_cache=None))[0]
    for k in ("success", "sim_steps", "injected", "f", "modes"):
        assert row[k] == board[k], (k, row[k], board[k])
    # the entry itself, bit for bit: read back from the cache by a new env, and run afresh by the harness
    again = gym.make("B2FFLibero-Object-Recover-v0", entry_cache=str(tmp_path / "e")).unwrapped
    obs2, info2 = again.reset(seed=0, options={"instance": inst["id"]})
    assert np.array_equal(obs2, obs) and info2 == info
    from b2ff_policy.harness import recovery_entry

    fresh = recovery_entry(board_env, pol, inst, dataclasses.replace(EvalConfig(rules=("no-fix",)), entry_cache=None))
    assert fresh is not None and fresh.info["episode_sim_steps"] == info["step"]
    assert all(np.array_equal(fresh.obs[k], again._obs[k]) for k in fresh.obs)
