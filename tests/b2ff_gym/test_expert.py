"""Scripted expert: per-task success on a sample of every suite, and recovery after each failure type.

The full sweep (40 tasks x 50 init states) is ``benchmarks/expert_success.py``; here a sample that
covers every skill (pick-place into a basket / onto a plate / onto a cabinet, drawer, stove knob).
"""

from __future__ import annotations

import numpy as np
import pytest

from b2ff_gym.expert import ExpertConfig, ScriptedExpert, make_skill, plan_goals, run_expert_episode
from b2ff_gym.recoverability import expert_recovers

# (suite, task, init states): one task per skill; every suite is represented
SAMPLE = [
    ("Object", 0, (0, 7)),  # in basket (floor scene)
    ("Spatial", 0, (0, 11)),  # bowl on plate
    ("Goal", 0, (0,)),  # open the middle drawer (side grasp + pull)
    ("Goal", 7, (0,)),  # turn on the stove (grasp the knob, turn the wrist)
    ("Goal", 2, (0,)),  # wine bottle on top of the cabinet (carry over tall fixtures)
    ("Goal", 5, (0,)),  # drag the plate (flat and wide: no grasp) in front of the stove
    ("Long", 7, (0,)),  # two objects into the basket: a sequence of sub-goals
    ("Long", 8, (0,)),  # two moka pots on one burner (handle grasps, free spot in the region)
    ("Long", 9, (0,)),  # mug into the microwave from its open side (handle grasp), then close the door
    ("Goal", 3, (1,)),  # bowl out of the drawer's way, open the drawer, put the bowl in
]


@pytest.mark.parametrize(("suite", "task", "inits"), SAMPLE, ids=[f"{s}-{t}" for s, t, _ in SAMPLE])
def test_expert_solves_task(cached_env, suite, task, inits):
    env = cached_env(f"B2FFLibero-{suite}-v0", obs_mode="state", task_id=task)
    for i in inits:
        ep = run_expert_episode(env, {"init_state_id": i})
        assert ep["success"], f"{suite} task {task} init {i}: ended in phase {ep['phase']} after {ep['steps']} steps"
        assert ep["info"]["is_success"]


def test_expert_actions_are_valid_and_deterministic(cached_env):
    env = cached_env("B2FFLibero-Spatial-v0", obs_mode="state", task_id=0)
    runs = []
    for _ in range(2):
        obs, _ = env.reset(seed=0, options={"init_state_id": 3})
        ex = ScriptedExpert(env)
        acts = []
        for _ in range(40):
            a = ex.act(obs)
            assert a.shape == (7,) and a.dtype == np.float32 and np.all(np.abs(a) <= 1.0)
            acts.append(a)
            obs, *_ = env.step(a)
        runs.append(np.stack(acts))
    np.testing.assert_array_equal(runs[0], runs[1])


# one instance per failure type, injected while the expert is still working (its episodes are short)
FAILURES = [
    ("Spatial", 0, {"type": "gripper_xy", "bin": 1, "step": 40}),
    ("Spatial", 0, {"type": "object_xy", "bin": 2, "step": 40}),
    ("Spatial", 0, {"type": "object_laydown", "bin": 1, "step": 5}),
    ("Goal", 7, {"type": "gripper_xy", "bin": 2, "step": 50}),
]


@pytest.mark.parametrize(("suite", "task", "failure"), FAILURES, ids=[f"{s}-{t}-{f['type']}" for s, t, f in FAILURES])
def test_expert_recovers_after_failure(cached_env, suite, task, failure):
    env = cached_env(f"B2FFLibero-{suite}-Inject-v0", obs_mode="state", task_id=task)
    res = expert_recovers(env, {"suite": suite, "task_id": task, "init_state_id": 0, "failure": failure})
    assert res["injected"], "the failure was not injected: the check would be vacuous"
    assert res["success"], res


def test_goal_planning_orders_subgoals():
    goals = plan_goals(
        [["close", "white_cabinet_1_bottom_region"], ["in", "akita_black_bowl_1", "white_cabinet_1_bottom_region"]]
    )
    assert [g[0] for g in goals] == ["in", "close"]  # fill the drawer before closing it
    goals = plan_goals([["turnon", "flat_stove_1"], ["on", "moka_pot_1", "flat_stove_1_cook_region"]])
    assert goals[0][0] == "on"


def test_unknown_predicate_raises_with_known_ones(cached_env):
    env = cached_env("B2FFLibero-Spatial-v0", obs_mode="state", task_id=0)
    env.reset(seed=0)
    ex = ScriptedExpert(env, ExpertConfig())
    with pytest.raises(ValueError, match="no expert skill for goal predicate.*known: on, in"):
        make_skill(ex, ["levitate", "akita_black_bowl_1"])


def test_roofed_region_gets_a_side_insertion(cached_env):
    """The microwave's heating region has a roof: the expert finds its open side (-y, facing the robot's
    side of the table), aims inside the region, and keeps the drawer regions (opened first) top-down."""
    from b2ff_gym.expert import Insert, PickPlace

    env = cached_env("B2FFLibero-Long-v0", obs_mode="state", task_id=9)
    env.reset(seed=0, options={"init_state_id": 0})
    ex = ScriptedExpert(env)
    skill = make_skill(ex, ["in", "white_yellow_mug_1", "microwave_1_heating_region"])
    assert isinstance(skill, Insert)
    np.testing.assert_allclose(skill.n, [0.0, 1.0, 0.0], atol=1e-6)  # into the box along +y
    site = ex.scene.site("microwave_1_heating_region")
    assert 0.0 < skill.final[1] - (site[1] - 0.0835) < 0.03  # just inside the region's front bound
    assert abs(skill.face - 0.251) < 0.01  # the roof's front edge
    assert skill.floor == pytest.approx(0.945, abs=0.005)
    env3 = cached_env("B2FFLibero-Goal-v0", obs_mode="state", task_id=3)
    env3.reset(seed=0, options={"init_state_id": 0})
    ex3 = ScriptedExpert(env3)
    drawer_in = make_skill(ex3, ["in", "akita_black_bowl_1", "wooden_cabinet_1_top_region"])
    assert type(drawer_in) is PickPlace


def test_an_object_already_in_a_basket_is_no_roof(cached_env):
    """Only the region's own fixture can make it 'roofed': the second object of a two-object basket
    task is placed top-down even though the first one already sits under the ray."""
    from b2ff_gym.expert import PickPlace, enclosed

    env = cached_env("B2FFLibero-Long-v0", obs_mode="state", task_id=0)
    env.reset(seed=0, options={"init_state_id": 0})
    ex = ScriptedExpert(env)
    s = ex.scene
    e = env.unwrapped.raw_env.env
    site = s.site("basket_1_contain_region")
    adr = e.sim.model.get_joint_qpos_addr(e.objects_dict["alphabet_soup_1"].joints[-1])
    e.sim.data.qpos[adr[0] : adr[0] + 3] = [site[0], site[1], site[2] + 0.02]  # the soup in the basket
    e.sim.forward()
    assert s.surface_z(site[:2], s.robot_bodies) > site[2] + 0.02  # something is above the region now
    assert not enclosed(s, "basket_1_contain_region")
    assert type(make_skill(ex, ["in", "tomato_sauce_1", "basket_1_contain_region"])) is PickPlace


def test_takeover_expert_anchored_to_the_reset_pose_finishes_from_a_rotated_wrist(cached_env):
    """Expert takeover mid-episode (``b2ff collect-takeovers``): after 10 steps of another controller that
    rotated the wrist, a fresh expert given the episode's reset ``home_pose`` opens the drawer."""
    from b2ff_gym.demos import record_expert

    env = cached_env("B2FFLibero-Goal-v0", obs_mode="state", task_id=0)
    obs, info = env.reset(seed=0, options={"init_state_id": 0})
    anchor = ScriptedExpert(env).home_pose
    for _ in range(10):
        obs, _, _, _, info = env.step(np.array([1.0, 0.8, -1.0, -1.0, -1.0, 1.0, -1.0], np.float32))
    rot_moved = ScriptedExpert(env).home_pose[1]
    assert not np.allclose(rot_moved, anchor[1], atol=0.05)  # the wrist did turn: the anchor matters
    ep = record_expert(env, obs, info, noise_std=0.0, rng=np.random.default_rng(0), home_pose=anchor)
    assert ep["success"], f"ended after {ep['steps']} steps"
    assert ep["arrays"]["states"][0][0] > 0  # recorded from the mid-episode state on, not from a reset


def test_relocation_clears_the_drawer_in_one_move(cached_env):
    """Goal task 3 (bowl under the top drawer's sweep): one pick-and-place moves the bowl to a spot that
    stays clear of the opened drawer after the release (init 0 used to need a second relocation), and the
    drawer skill starts early: the short hop (low carry, rising while moving across, a quick release) takes
    75 steps on this init, against 86 for a generic pick-and-place (the episode has 300 for everything)."""
    env = cached_env("B2FFLibero-Goal-v0", obs_mode="state", task_id=3)
    obs, _ = env.reset(seed=0, options={"init_state_id": 0})
    expert = ScriptedExpert(env)
    releases, last, steps = 0, None, 0
    while not expert.phase.startswith("drawer") and steps < 200:
        obs, *_ = env.step(expert.act(obs))
        steps += 1
        releases += expert.phase == "relocate:release" and last != "relocate:release"
        last = expert.phase
    assert expert.phase.startswith("drawer"), f"still {expert.phase} after {steps} steps"
    assert releases == 1
    assert expert.scene.predicate(["clear", "akita_black_bowl_1", "wooden_cabinet_1_top_level"])
    assert steps < 80
