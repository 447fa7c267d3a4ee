"""LIBERO-Goal / LIBERO-Long task tables against the reference (libero_tasks.md 2.3, 2.4), aliases, init states."""

import jax
import numpy as np
import pytest

from dynin_jax.envs import mjx_libero
from dynin_jax.envs.mjx_libero import scene, tasks
from dynin_jax.envs.mjx_libero.tasks import Pred

# Independent copy of the reference's eval prompts (libero_tasks.md section 2.3 / 2.4).
GOAL = ["open the middle drawer of the cabinet", "put the bowl on the stove", "put the wine bottle on top of the cabinet",
        "open the top drawer and put the bowl inside", "put the bowl on top of the cabinet",
        "push the plate to the front of the stove", "put the cream cheese in the bowl", "turn on the stove",
        "put the bowl on the plate", "put the wine bottle on the rack"]
LONG = ["put both the alphabet soup and the tomato sauce in the basket",
        "put both the cream cheese box and the butter in the basket", "turn on the stove and put the moka pot on it",
        "put the black bowl in the bottom drawer of the cabinet and close it",
        "put the white mug on the left plate and put the yellow and white mug on the right plate",
        "pick up the book and place it in the back compartment of the caddy",
        "put the white mug on the plate and put the chocolate pudding to the right of the plate",
        "put both the alphabet soup and the cream cheese box in the basket", "put both moka pots on the stove",
        "put the yellow and white mug in the microwave and close it"]
SCENE_IDS = ["LIVING_ROOM_SCENE2", "LIVING_ROOM_SCENE2", "KITCHEN_SCENE3", "KITCHEN_SCENE4", "LIVING_ROOM_SCENE5",
             "STUDY_SCENE1", "LIVING_ROOM_SCENE6", "LIVING_ROOM_SCENE1", "KITCHEN_SCENE8", "KITCHEN_SCENE6"]


def test_four_suites_forty_tasks_and_aliases():
    assert tasks.SUITES == ("libero_spatial", "libero_object", "libero_goal", "libero_10")
    assert tasks.SUITE_ALIASES == {"spatial": "libero_spatial", "object": "libero_object", "goal": "libero_goal",
                                   "long": "libero_10"}
    assert len(tasks.TASKS) == 40 and len(mjx_libero.list_tasks()) == 40
    for alias, suite in tasks.SUITE_ALIASES.items():
        ts = tasks.suite_tasks(alias)
        assert [t.index for t in ts] == list(range(10)) and {t.suite for t in ts} == {suite}
        assert ts == tasks.suite_tasks(suite)
    assert tasks.get_task("goal/3") is tasks.get_task("libero_goal/3")
    with pytest.raises(ValueError, match="unknown suite 'libero_100'"):
        tasks.suite_tasks("libero_100")


def test_instructions_match_the_reference():
    assert [t.instruction for t in tasks.suite_tasks("libero_goal")] == GOAL
    assert [t.instruction for t in tasks.suite_tasks("libero_10")] == LONG
    for t in tasks.suite_tasks("libero_goal"):
        assert t.name == t.instruction.replace(" ", "_") and t.max_steps == 300 and t.scene == "tabletop"
    for t, sid in zip(tasks.suite_tasks("libero_10"), SCENE_IDS):
        assert t.name == f"{sid}_{t.instruction.replace(' ', '_')}" and t.language == t.instruction
        assert t.max_steps == 520 and t.scene_id == sid
        # the eval-prompt form (no SCENEk_ prefix) finds the task too
        assert tasks.get_task(f"libero_10/{t.instruction}") is t


def test_goal_suite_language_goals_and_layout():
    t = tasks.get_task("libero_goal/0")
    assert t.language == "Open the middle layer of the drawer"
    assert t.goal == (Pred("Open", ("wooden_cabinet_1_middle_region",)),)
    assert tasks.get_task("libero_goal/6").language == "Put the cream cheese on the bowl"
    assert tasks.get_task("libero_goal/6").goal == (Pred("On", ("cream_cheese_1", "akita_black_bowl_1")),)
    assert tasks.get_task("libero_goal/7").goal == (Pred("Turnon", ("flat_stove_1",)),)
    assert tasks.get_task("libero_goal/9").goal == (Pred("On", ("wine_bottle_1", "wine_rack_1_top_region")),)
    assert t.objects == (("akita_black_bowl_1", "akita_black_bowl"), ("cream_cheese_1", "cream_cheese"),
                         ("wine_bottle_1", "wine_bottle"), ("plate_1", "plate"))
    assert t.fixtures == (("wooden_cabinet_1", "wooden_cabinet", "cabinet_region"),
                          ("flat_stove_1", "flat_stove", "stove_region"),
                          ("wine_rack_1", "wine_rack", "wine_rack_region"))
    assert t.regions["stove_front_region"] == tasks.Region(-0.09, 0.17, -0.01, 0.25)
    assert t.regions["cabinet_region"].yaw == (np.pi, np.pi)
    assert len(t.init) == 7 and t.init[0] == Pred("On", ("wine_bottle_1", "main_table_wine_bottle_region"))
    assert all(u.init == t.init for u in tasks.suite_tasks("libero_goal"))       # one layout, ten goals


def test_long_suite_goals_fixture_joints_and_scenes():
    t3 = tasks.get_task("libero_10/3")
    assert t3.goal == (Pred("Close", ("white_cabinet_1_bottom_region",)),
                       Pred("In", ("akita_black_bowl_1", "white_cabinet_1_bottom_region")))
    assert t3.init[-1] == Pred("Open", ("white_cabinet_1_bottom_region",))
    assert t3.init_joints == (("white_cabinet_1_bottom_level", (-0.16, -0.14)),)
    t8 = tasks.get_task("libero_10/8")
    assert t8.init_joints == (("flat_stove_1_button", (0.5, 2.1)),) and t8.goal[-1] == Pred("Turnon", ("flat_stove_1",))
    t9 = tasks.get_task("libero_10/9")
    assert t9.init_joints == (("microwave_1_microjoint", (-2.094, -1.3)),)
    assert t9.goal == (Pred("In", ("white_yellow_mug_1", "microwave_1_heating_region")), Pred("Close", ("microwave_1",)))
    assert tasks.get_task("libero_10/0").init == tasks.get_task("libero_10/1").init          # same scene
    assert [o for o, _ in tasks.get_task("libero_10/4").objects] == [
        "plate_1", "plate_2", "red_coffee_mug_1", "white_yellow_mug_1", "porcelain_mug_1"]
    t5 = tasks.get_task("libero_10/5")
    assert t5.scene == "study" and t5.regions["black_book_init_region"].yaw == (-np.pi / 2, -np.pi / 4)
    # study_table regions are offset by the workspace origin (-0.2, 0)
    assert scene.region_world(t5, "desk_caddy_init_region")[0] == pytest.approx((-0.4, -0.14))
    assert {t.scene for t in tasks.suite_tasks("libero_10")} == {"kitchen", "living_room", "study"}


@pytest.mark.parametrize("suite", ["libero_goal", "libero_10"])
def test_stored_initial_states_load_and_respect_the_init(suite):
    for t in tasks.suite_tasks(suite):
        env = mjx_libero.make(t.full_name, num_envs=2)
        q = env.fixed_init_qpos
        assert q.shape == (50, env.model.nq) and q.dtype == np.float32
        assert len({tuple(np.round(r, 4)) for r in q}) == 50
        for j, (lo, hi) in t.init_joints:               # open drawer / open door / stove on
            v = q[:, env.index.joint_qpos[j]]
            assert np.all(v > lo - 0.01) and np.all(v < hi + 0.01), (j, v.min(), v.max())
        for j, a in env.index.joint_qpos.items():       # other fixture joints start near 0
            if j not in dict(t.init_joints):
                assert np.all(np.abs(q[:, a]) < 0.012), j
        s = env.reset(jax.random.key(0), init_ids=[0, 49])
        np.testing.assert_allclose(s.ro.qpos, q[[0, 49]].astype(np.float64), atol=1e-7)


@pytest.mark.parametrize("suite", ["libero_goal", "libero_10"])
def test_goal_false_in_every_stored_initial_state(suite):
    for t in tasks.suite_tasks(suite):
        env = mjx_libero.make(t.full_name, num_envs=50)
        s = env.reset(jax.random.key(0), init_ids=np.arange(50))
        assert not np.any(env.success(s)), t.full_name


def test_goal_states_regenerate_from_the_seed():
    from dynin_jax.envs.mjx_libero import generate_init_states as init_states
    t = tasks.get_task("libero_goal/5")
    stored = mjx_libero.make(t.full_name).fixed_init_qpos
    np.testing.assert_allclose(init_states.generate(t), stored, atol=1e-5)
