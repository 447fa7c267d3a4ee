"""Task registry: LIBERO names, instructions, goals, step limits, name errors."""

import pytest

from dynin_jax.envs import mjx_libero
from dynin_jax.envs.mjx_libero import tasks


def test_twenty_tasks_in_libero_order():
    spatial = mjx_libero.list_tasks("libero_spatial")
    obj = mjx_libero.list_tasks("libero_object")
    assert len(spatial) == 10 and len(obj) == 10
    assert spatial[0] == ("libero_spatial/pick_up_the_black_bowl_between_the_plate_and_the_ramekin_and_place_it_"
                          "on_the_plate")
    assert spatial[4].endswith("in_the_top_drawer_of_the_wooden_cabinet_and_place_it_on_the_plate")
    assert obj[3] == "libero_object/pick_up_the_bbq_sauce_and_place_it_in_the_basket"


def test_instructions_languages_and_goals():
    t = tasks.get_task("libero_spatial/3")
    assert t.instruction == "pick up the black bowl on the cookie box and place it on the plate"
    assert t.language == "Pick the akita black bowl on the cookies box and place it on the plate"
    assert t.goal == (tasks.Pred("On", ("akita_black_bowl_1", "plate_1")),)
    assert t.max_steps == 220
    t = tasks.get_task("libero_spatial/4")
    assert t.language == "Pick the akita black bowl in the top layer of the wooden cabinet and place it on the plate"
    assert t.init_joints == (("wooden_cabinet_1_top_level", (-0.16, -0.14)),)
    o = tasks.get_task("libero_object/9")
    assert o.instruction == "pick up the orange juice and place it in the basket"
    assert o.language == "Pick the orange juice and place it in the basket"
    assert o.goal == (tasks.Pred("In", ("orange_juice_1", "basket_1_contain_region")),)
    assert o.max_steps == 280
    # region set B swaps the target and other_object_region_0 boxes
    assert o.regions["target_object_region"] == tasks.Region(0.025, -0.125, 0.075, -0.075)
    assert tasks.get_task("libero_object/0").regions["target_object_region"].x0 == -0.145


def test_lookup_by_index_and_spaces():
    a = tasks.get_task("libero_object/2")
    assert tasks.get_task("libero_object/pick up the salad dressing and place it in the basket") is a


def test_unknown_names_suggest_the_closest():
    with pytest.raises(ValueError, match="did you mean 'libero_spatial/pick_up_the_black_bowl_on_the_stove"):
        tasks.get_task("libero_spatial/pick_up_the_black_bowl_on_the_stov_and_place_it_on_the_plate")
    with pytest.raises(ValueError, match="did you mean 'libero_spatial'"):
        tasks.get_task("libero_spatail/0")
    with pytest.raises(ValueError, match="out of range"):
        tasks.get_task("libero_object/10")
    with pytest.raises(ValueError, match="<suite>/<task>"):
        tasks.get_task("libero_spatial")
    with pytest.raises(ValueError, match="did you mean"):
        mjx_libero.make("libero_object/pick_up_the_ketchap_and_place_it_in_the_basket")


def test_stored_initial_states_regenerate_from_the_seed():
    import numpy as np

    from dynin_jax.envs.mjx_libero import generate_init_states as init_states
    task = tasks.get_task("libero_spatial/3")
    env = mjx_libero.make(task.full_name)
    stored = env.fixed_init_qpos
    assert stored.shape == (50, env.model.nq) and stored.dtype == np.float32
    again = init_states.generate(task)
    np.testing.assert_allclose(again, stored, atol=1e-5)
    assert len({tuple(np.round(q, 4)) for q in stored}) == 50          # 50 distinct layouts
