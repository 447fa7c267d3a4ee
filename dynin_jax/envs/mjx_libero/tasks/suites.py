"""The 40 LIBERO tasks of the four suites (Spatial, Object, Goal, Long; reference/libero_tasks.md section 2) and
their lookup by name, index or suite alias.

Instructions are the eval prompts (file-name form); `language` is the BDDL `(:language ...)`; goals are
the BDDL `(:goal (And ...))` lists; regions are the BDDL `(:ranges ...)` in the workspace frame.
"""

from __future__ import annotations

import difflib
import math

from .spec import (MAX_STEPS, SUITE_ALIASES, SUITES, Pred, Region, TaskSpec, fixtures_from_init, init_joints_from,
                   parse_preds)


def _name(instruction: str) -> str:
    return instruction.replace(" ", "_")


# ---- libero_spatial ------------------------------------------------------------------------------

_SPATIAL_REGIONS = {
    "plate_region": Region(0.05, 0.19, 0.07, 0.21),
    "next_to_plate_region": Region(0.0, 0.3, 0.02, 0.32),
    "box_region": Region(0.06, 0.02, 0.08, 0.04),
    "next_to_box_region": Region(0.12, -0.08, 0.14, -0.06),
    "between_plate_ramekin_region": Region(-0.06, 0.19, -0.04, 0.21),
    "ramekin_region": Region(-0.21, 0.19, -0.19, 0.21),
    "next_to_ramekin_region": Region(-0.19, 0.31, -0.17, 0.33),
    "table_center": Region(-0.1, -0.01, -0.05, 0.01),
    "table_front": Region(0.19, -0.01, 0.21, 0.01),
    "cabinet_region": Region(0.02, -0.28, 0.04, -0.26, (2.6613777765410678, 2.7242096296128633)),
    "stove_region": Region(-0.42, -0.15, -0.4, -0.13),
}
_SPATIAL_OBJECTS = (("akita_black_bowl_1", "akita_black_bowl"), ("akita_black_bowl_2", "akita_black_bowl"),
                    ("cookies_1", "cookies"), ("glazed_rim_porcelain_ramekin_1", "glazed_rim_porcelain_ramekin"),
                    ("plate_1", "plate"))
_SPATIAL_FIXTURES = (("wooden_cabinet_1", "wooden_cabinet", "cabinet_region"),
                     ("flat_stove_1", "flat_stove", "stove_region"))
_SPATIAL_COMMON = (Pred("On", ("plate_1", "main_table_plate_region")),
                   Pred("On", ("cookies_1", "main_table_box_region")),
                   Pred("On", ("glazed_rim_porcelain_ramekin_1", "main_table_ramekin_region")))

_B1, _B2 = "akita_black_bowl_1", "akita_black_bowl_2"
# (eval phrase, BDDL phrase, bowl_1 init, bowl_2 init, extra joint ranges)
_SPATIAL = (
    ("between the plate and the ramekin", None, Pred("On", (_B1, "main_table_between_plate_ramekin_region")),
     Pred("On", (_B2, "main_table_next_to_ramekin_region")), ()),
    ("next to the ramekin", None, Pred("On", (_B1, "main_table_next_to_ramekin_region")),
     Pred("On", (_B2, "main_table_next_to_box_region")), ()),
    ("from table center", None, Pred("On", (_B1, "main_table_table_center")),
     Pred("On", (_B2, "main_table_next_to_plate_region")), ()),
    ("on the cookie box", "on the cookies box", Pred("On", (_B1, "cookies_1")),
     Pred("On", (_B2, "wooden_cabinet_1_top_side")), ()),
    ("in the top drawer of the wooden cabinet", "in the top layer of the wooden cabinet",
     Pred("In", (_B1, "wooden_cabinet_1_top_region")), Pred("On", (_B2, "wooden_cabinet_1_top_side")),
     (("wooden_cabinet_1_top_level", (-0.16, -0.14)),)),
    ("on the ramekin", None, Pred("On", (_B1, "glazed_rim_porcelain_ramekin_1")), Pred("On", (_B2, "cookies_1")), ()),
    ("next to the cookie box", "next to the cookies box", Pred("On", (_B1, "main_table_next_to_box_region")),
     Pred("On", (_B2, "flat_stove_1_cook_region")), ()),
    ("on the stove", None, Pred("On", (_B1, "flat_stove_1_cook_region")),
     Pred("On", (_B2, "wooden_cabinet_1_top_side")), ()),
    ("next to the plate", None, Pred("On", (_B1, "main_table_next_to_plate_region")),
     Pred("On", (_B2, "main_table_next_to_ramekin_region")), ()),
    ("on the wooden cabinet", None, Pred("On", (_B1, "wooden_cabinet_1_top_side")),
     Pred("On", (_B2, "flat_stove_1_cook_region")), ()),
)


def _spatial_tasks():
    out = []
    for i, (phrase, bddl_phrase, init1, init2, joints) in enumerate(_SPATIAL):
        instr = f"pick up the black bowl {phrase} and place it on the plate"
        language = f"Pick the akita black bowl {bddl_phrase or phrase} and place it on the plate"
        out.append(TaskSpec(
            suite="libero_spatial", index=i, name=_name(instr), instruction=instr, language=language,
            scene="tabletop", workspace="main_table", objects=_SPATIAL_OBJECTS, fixtures=_SPATIAL_FIXTURES,
            regions=_SPATIAL_REGIONS, init=_SPATIAL_COMMON + (init1, init2), init_joints=joints,
            goal=(Pred("On", (_B1, "plate_1")),), max_steps=MAX_STEPS["libero_spatial"]))
    return out


# ---- libero_object ---------------------------------------------------------------------------------

_OBJ_A = Region(-0.145, -0.265, -0.095, -0.215)
_OBJ_B = Region(0.025, -0.125, 0.075, -0.075)
_OBJECT_REGIONS_COMMON = {
    "bin_region": Region(-0.01, 0.25, 0.01, 0.27),
    "other_object_region_1": Region(-0.175, 0.035, -0.125, 0.085),
    "other_object_region_2": Region(0.075, -0.225, 0.125, -0.175),
    "other_object_region_3": Region(0.125, 0.005, 0.175, 0.055),
    "other_object_region_4": Region(-0.225, -0.105, -0.175, -0.055),
}
_OBJECT = (
    ("alphabet_soup", "A", ("salad_dressing", "cream_cheese", "milk", "tomato_sauce", "butter")),
    ("cream_cheese", "B", ("alphabet_soup", "milk", "tomato_sauce", "butter", "orange_juice")),
    ("salad_dressing", "B", ("ketchup", "alphabet_soup", "cream_cheese", "milk", "tomato_sauce")),
    ("bbq_sauce", "B", ("chocolate_pudding", "ketchup", "salad_dressing", "alphabet_soup", "cream_cheese")),
    ("ketchup", "A", ("bbq_sauce", "salad_dressing", "alphabet_soup", "cream_cheese", "milk")),
    ("tomato_sauce", "B", ("milk", "butter", "orange_juice", "chocolate_pudding", "bbq_sauce")),
    ("butter", "A", ("tomato_sauce", "orange_juice", "chocolate_pudding", "bbq_sauce", "ketchup")),
    ("milk", "A", ("cream_cheese", "tomato_sauce", "butter", "orange_juice", "chocolate_pudding")),
    ("chocolate_pudding", "A", ("orange_juice", "bbq_sauce", "ketchup", "salad_dressing", "alphabet_soup")),
    ("orange_juice", "B", ("butter", "chocolate_pudding", "bbq_sauce", "ketchup", "salad_dressing")),
)


def _object_tasks():
    out = []
    for i, (target, region_set, others) in enumerate(_OBJECT):
        regions = dict(_OBJECT_REGIONS_COMMON)
        regions["target_object_region"] = _OBJ_A if region_set == "A" else _OBJ_B
        regions["other_object_region_0"] = _OBJ_B if region_set == "A" else _OBJ_A
        spoken = target.replace("_", " ")
        instr = f"pick up the {spoken} and place it in the basket"
        objects = ((f"{target}_1", target),) + tuple((f"{o}_1", o) for o in others) + (("basket_1", "basket"),)
        init = ((Pred("On", ("basket_1", "floor_bin_region")), Pred("On", (f"{target}_1", "floor_target_object_region")))
                + tuple(Pred("On", (f"{o}_1", f"floor_other_object_region_{k}")) for k, o in enumerate(others)))
        out.append(TaskSpec(
            suite="libero_object", index=i, name=_name(instr), instruction=instr,
            language=f"Pick the {spoken} and place it in the basket", scene="floor", workspace="floor",
            objects=objects, fixtures=(), regions=regions, init=init, init_joints=(),
            goal=(Pred("In", (f"{target}_1", "basket_1_contain_region")),), max_steps=MAX_STEPS["libero_object"]))
    return out


_FIXTURE_TYPES = ("wooden_cabinet", "white_cabinet", "flat_stove", "wine_rack", "microwave", "desk_caddy")


# ---- libero_goal -----------------------------------------------------------------------------------

_GOAL_REGIONS = {
    "plate_region": Region(0.04, -0.03, 0.06, -0.01),
    "akita_black_bowl_region": Region(-0.1, -0.01, -0.08, 0.01),
    "wine_bottle_region": Region(-0.21, -0.06, -0.19, -0.04),
    "cream_cheese_region": Region(-0.06, 0.12, -0.04, 0.14),
    "stove_front_region": Region(-0.09, 0.17, -0.01, 0.25),
    "cabinet_region": Region(0.02, -0.25, 0.04, -0.23, (math.pi, math.pi)),
    "stove_region": Region(-0.42, 0.2, -0.4, 0.22),
    "wine_rack_region": Region(-0.27, -0.27, -0.25, -0.25, (math.pi, math.pi)),
}
_GOAL_INIT = parse_preds(
    "(On wine_bottle_1 main_table_wine_bottle_region) (On akita_black_bowl_1 main_table_akita_black_bowl_region) "
    "(On plate_1 main_table_plate_region) (On cream_cheese_1 main_table_cream_cheese_region) "
    "(On wooden_cabinet_1 main_table_cabinet_region) (On flat_stove_1 main_table_stove_region) "
    "(On wine_rack_1 main_table_wine_rack_region)")
_GOAL_OBJECTS = (("akita_black_bowl_1", "akita_black_bowl"), ("cream_cheese_1", "cream_cheese"),
                 ("wine_bottle_1", "wine_bottle"), ("plate_1", "plate"))
# (eval prompt, BDDL :language, goal)
_GOAL = (
    ("open the middle drawer of the cabinet", "Open the middle layer of the drawer",
     "(And (Open wooden_cabinet_1_middle_region))"),
    ("put the bowl on the stove", "Put the bowl on the stove", "(And (On akita_black_bowl_1 flat_stove_1_cook_region))"),
    ("put the wine bottle on top of the cabinet", "Put the wine bottle on the top of the drawer",
     "(And (On wine_bottle_1 wooden_cabinet_1_top_side))"),
    ("open the top drawer and put the bowl inside", "Open the top layer of the drawer and put the bowl inside",
     "(And (In akita_black_bowl_1 wooden_cabinet_1_top_region))"),
    ("put the bowl on top of the cabinet", "Put the bowl on the top of the drawer",
     "(And (On akita_black_bowl_1 wooden_cabinet_1_top_side))"),
    ("push the plate to the front of the stove", "Push the plate to the front of the stove",
     "(And (On plate_1 main_table_stove_front_region))"),
    ("put the cream cheese in the bowl", "Put the cream cheese on the bowl", "(And (On cream_cheese_1 akita_black_bowl_1))"),
    ("turn on the stove", "Turn on the stove", "(And (Turnon flat_stove_1))"),
    ("put the bowl on the plate", "Put the bowl on the plate", "(And (On akita_black_bowl_1 plate_1))"),
    ("put the wine bottle on the rack", "Put the wine bottle on the rack", "(And (On wine_bottle_1 wine_rack_1_top_region))"),
)


def _goal_tasks():
    fixtures = fixtures_from_init(_GOAL_INIT, _FIXTURE_TYPES, "main_table")
    return [TaskSpec(suite="libero_goal", index=i, name=_name(instr), instruction=instr, language=language,
                     scene="tabletop", workspace="main_table", objects=_GOAL_OBJECTS, fixtures=fixtures,
                     regions=_GOAL_REGIONS, init=_GOAL_INIT, init_joints=(), goal=parse_preds(goal),
                     max_steps=MAX_STEPS["libero_goal"])
            for i, (instr, language, goal) in enumerate(_GOAL)]


# ---- libero_10 (LIBERO-Long) -------------------------------------------------------------------------

def _r(x0, y0, x1, y1, yaw=(0.0, 0.0)):
    return Region(x0, y0, x1, y1, yaw)


_PI = math.pi
_LONG_SCENES = {   # scene id -> (scene, workspace, regions without the '_region' suffix)
    "KITCHEN_SCENE3": ("kitchen", "kitchen_table", {
        "flat_stove_init": _r(-0.21, 0.19, -0.19, 0.21), "frypan_init": _r(-0.075, -0.275, -0.025, -0.225),
        "moka_pot_init": _r(0.025, -0.025, 0.075, 0.025)}),
    "KITCHEN_SCENE4": ("kitchen", "kitchen_table", {
        "white_cabinet_init": _r(-0.01, 0.29, 0.01, 0.31), "wine_rack_init": _r(-0.11, -0.31, -0.09, -0.29, (_PI, _PI)),
        "akita_black_bowl_init": _r(0.005, -0.075, 0.055, -0.025),
        "wine_bottle_init": _r(-0.175, 0.025, -0.125, 0.075)}),
    "KITCHEN_SCENE6": ("kitchen", "kitchen_table", {
        "microwave_init": _r(-0.01, 0.34, 0.01, 0.36), "white_yellow_mug_init": _r(-0.025, -0.025, 0.025, 0.025),
        "porcelain_mug_init": _r(-0.125, -0.275, -0.075, -0.225), "porcelain_mug_front": _r(-0.05, -0.3, 0.05, -0.2)}),
    "KITCHEN_SCENE8": ("kitchen", "kitchen_table", {
        "flat_stove_init": _r(-0.21, -0.21, -0.19, -0.19), "moka_pot_right_init": _r(-0.075, 0.225, -0.025, 0.275),
        "moka_pot_left_init": _r(0.025, 0.025, 0.075, 0.075)}),
    "LIVING_ROOM_SCENE1": ("living_room", "living_room_table", {
        "basket_init": _r(-0.01, 0.25, 0.01, 0.27), "alphabet_soup_init": _r(0.025, -0.125, 0.075, -0.075),
        "cream_cheese_init": _r(-0.175, 0.035, -0.125, 0.085), "tomato_sauce_init": _r(0.075, -0.225, 0.125, -0.175),
        "ketchup_init": _r(-0.225, -0.175, -0.175, -0.125)}),
    "LIVING_ROOM_SCENE2": ("living_room", "living_room_table", {
        "basket_init": _r(-0.01, 0.25, 0.01, 0.27), "milk_init": _r(0.025, -0.125, 0.075, -0.075),
        "cream_cheese_init": _r(0.075, -0.225, 0.125, -0.175), "orange_juice_init": _r(-0.025, -0.275, 0.025, -0.225),
        "tomato_sauce_init": _r(-0.125, 0.025, -0.075, 0.075), "alphabet_soup_init": _r(-0.125, -0.175, -0.075, -0.125),
        "butter_init": _r(0.025, 0.025, 0.075, 0.075), "ketchup_init": _r(-0.275, -0.175, -0.225, -0.125)}),
    "LIVING_ROOM_SCENE5": ("living_room", "living_room_table", {
        "plate_left": _r(-0.025, -0.325, 0.025, -0.275), "plate_right": _r(-0.025, 0.275, 0.025, 0.325),
        "porcelain_mug_init": _r(-0.125, -0.175, -0.075, -0.125),
        "white_yellow_mug_init": _r(-0.075, 0.075, -0.025, 0.125),
        "red_coffee_mug_init": _r(-0.225, -0.025, -0.175, 0.025)}),
    "LIVING_ROOM_SCENE6": ("living_room", "living_room_table", {
        "plate_left": _r(0.1, -0.15, 0.2, -0.05), "plate_right": _r(0.1, 0.05, 0.2, 0.15),
        "plate_init": _r(0.125, -0.025, 0.175, 0.025), "porcelain_mug_init": _r(-0.125, -0.175, -0.075, -0.125),
        "chocolate_pudding_init": _r(-0.075, 0.075, -0.025, 0.125),
        "red_coffee_mug_init": _r(-0.225, -0.025, -0.175, 0.025)}),
    "STUDY_SCENE1": ("study", "study_table", {
        "desk_caddy_init": _r(-0.21, -0.15, -0.19, -0.13, (_PI, _PI)),
        "black_book_init": _r(-0.025, 0.125, 0.025, 0.175, (-_PI / 2, -_PI / 4)),
        "white_yellow_mug_init": _r(0.075, -0.025, 0.125, 0.025),
        "desk_caddy_right": _r(-0.25, 0.1, -0.15, 0.2, (_PI, _PI))}),
}
_LR2_INIT = ("(On alphabet_soup_1 living_room_table_alphabet_soup_init_region) (On cream_cheese_1 "
             "living_room_table_cream_cheese_init_region) (On tomato_sauce_1 living_room_table_tomato_sauce_init_region) "
             "(On ketchup_1 living_room_table_ketchup_init_region) (On milk_1 living_room_table_milk_init_region) "
             "(On orange_juice_1 living_room_table_orange_juice_init_region) (On butter_1 "
             "living_room_table_butter_init_region) (On basket_1 living_room_table_basket_init_region)")
# (scene id, instruction, init (verbatim), goal (verbatim))
_LONG = (
    ("LIVING_ROOM_SCENE2", "put both the alphabet soup and the tomato sauce in the basket", _LR2_INIT,
     "(And (In alphabet_soup_1 basket_1_contain_region) (In tomato_sauce_1 basket_1_contain_region))"),
    ("LIVING_ROOM_SCENE2", "put both the cream cheese box and the butter in the basket", _LR2_INIT,
     "(And (In cream_cheese_1 basket_1_contain_region) (In butter_1 basket_1_contain_region))"),
    ("KITCHEN_SCENE3", "turn on the stove and put the moka pot on it",
     "(On flat_stove_1 kitchen_table_flat_stove_init_region) (On chefmate_8_frypan_1 kitchen_table_frypan_init_region) "
     "(On moka_pot_1 kitchen_table_moka_pot_init_region)",
     "(And (Turnon flat_stove_1) (On moka_pot_1 flat_stove_1_cook_region))"),
    ("KITCHEN_SCENE4", "put the black bowl in the bottom drawer of the cabinet and close it",
     "(On akita_black_bowl_1 kitchen_table_akita_black_bowl_init_region) (On wine_bottle_1 "
     "kitchen_table_wine_bottle_init_region) (On white_cabinet_1 kitchen_table_white_cabinet_init_region) "
     "(On wine_rack_1 kitchen_table_wine_rack_init_region) (Open white_cabinet_1_bottom_region)",
     "(And (Close white_cabinet_1_bottom_region) (In akita_black_bowl_1 white_cabinet_1_bottom_region))"),
    ("LIVING_ROOM_SCENE5", "put the white mug on the left plate and put the yellow and white mug on the right plate",
     "(On plate_1 living_room_table_plate_left_region) (On plate_2 living_room_table_plate_right_region) "
     "(On red_coffee_mug_1 living_room_table_red_coffee_mug_init_region) (On white_yellow_mug_1 "
     "living_room_table_white_yellow_mug_init_region) (On porcelain_mug_1 living_room_table_porcelain_mug_init_region)",
     "(And (On porcelain_mug_1 plate_1) (On white_yellow_mug_1 plate_2))"),
    ("STUDY_SCENE1", "pick up the book and place it in the back compartment of the caddy",
     "(On desk_caddy_1 study_table_desk_caddy_init_region) (On black_book_1 study_table_black_book_init_region) "
     "(On white_yellow_mug_1 study_table_white_yellow_mug_init_region)",
     "(And (In black_book_1 desk_caddy_1_back_contain_region))"),
    ("LIVING_ROOM_SCENE6", "put the white mug on the plate and put the chocolate pudding to the right of the plate",
     "(On plate_1 living_room_table_plate_init_region) (On red_coffee_mug_1 living_room_table_red_coffee_mug_init_region) "
     "(On chocolate_pudding_1 living_room_table_chocolate_pudding_init_region) (On porcelain_mug_1 "
     "living_room_table_porcelain_mug_init_region)",
     "(And (On porcelain_mug_1 plate_1) (On chocolate_pudding_1 living_room_table_plate_right_region))"),
    ("LIVING_ROOM_SCENE1", "put both the alphabet soup and the cream cheese box in the basket",
     "(On alphabet_soup_1 living_room_table_alphabet_soup_init_region) (On cream_cheese_1 "
     "living_room_table_cream_cheese_init_region) (On tomato_sauce_1 living_room_table_tomato_sauce_init_region) "
     "(On ketchup_1 living_room_table_ketchup_init_region) (On basket_1 living_room_table_basket_init_region)",
     "(And (In alphabet_soup_1 basket_1_contain_region) (In cream_cheese_1 basket_1_contain_region))"),
    ("KITCHEN_SCENE8", "put both moka pots on the stove",
     "(On flat_stove_1 kitchen_table_flat_stove_init_region) (On moka_pot_1 kitchen_table_moka_pot_right_init_region) "
     "(On moka_pot_2 kitchen_table_moka_pot_left_init_region) (Turnon flat_stove_1)",
     "(And (On moka_pot_1 flat_stove_1_cook_region) (On moka_pot_2 flat_stove_1_cook_region) (Turnon flat_stove_1))"),
    ("KITCHEN_SCENE6", "put the yellow and white mug in the microwave and close it",
     "(On porcelain_mug_1 kitchen_table_porcelain_mug_init_region) (On white_yellow_mug_1 "
     "kitchen_table_white_yellow_mug_init_region) (On microwave_1 kitchen_table_microwave_init_region) "
     "(Open microwave_1)",
     "(And (In white_yellow_mug_1 microwave_1_heating_region) (Close microwave_1))"),
)


def _long_tasks():
    out = []
    for i, (scene_id, instr, init_text, goal) in enumerate(_LONG):
        scene, ws, regions = _LONG_SCENES[scene_id]
        init = parse_preds(init_text)
        fixtures = fixtures_from_init(init, _FIXTURE_TYPES, ws)
        fixture_names = {f for f, _, _ in fixtures}
        objects = tuple((p.args[0], p.args[0].rsplit("_", 1)[0]) for p in init
                        if len(p.args) == 2 and p.args[0] not in fixture_names)
        out.append(TaskSpec(
            suite="libero_10", index=i, name=f"{scene_id}_{_name(instr)}", instruction=instr, language=instr,
            scene=scene, workspace=ws, objects=objects, fixtures=fixtures,
            regions={f"{k}_region": v for k, v in regions.items()}, init=init, init_joints=init_joints_from(init, fixtures),
            goal=parse_preds(goal), max_steps=MAX_STEPS["libero_10"], scene_id=scene_id))
    return out


TASKS: dict[str, TaskSpec] = {t.full_name: t for t in _spatial_tasks() + _object_tasks() + _goal_tasks()
                              + _long_tasks()}


def canonical_suite(suite: str) -> str:
    """'goal' -> 'libero_goal' (SUITE_ALIASES); full names pass through; ValueError otherwise."""
    suite = SUITE_ALIASES.get(suite, suite)
    if suite not in SUITES:
        hint = difflib.get_close_matches(suite, list(SUITES) + list(SUITE_ALIASES), n=1)
        raise ValueError(f"unknown suite {suite!r}" + (f"; did you mean {hint[0]!r}?" if hint else "")
                         + f" (available: {', '.join(SUITES)}; aliases: {', '.join(SUITE_ALIASES)})")
    return suite


def suite_tasks(suite: str) -> list[TaskSpec]:
    """The suite's 10 tasks in LIBERO's order (task_order_index 0); `suite` may be an alias ('goal')."""
    suite = canonical_suite(suite)
    return sorted((t for t in TASKS.values() if t.suite == suite), key=lambda t: t.index)


def get_task(name: str) -> TaskSpec:
    """'libero_spatial/<file name>' or 'libero_spatial/<index>' (spaces allowed instead of underscores)."""
    if not isinstance(name, str) or "/" not in name:
        raise ValueError(f"task name must look like '<suite>/<task>' (e.g. 'libero_spatial/0'), got {name!r}")
    suite, task = name.split("/", 1)
    suite = SUITE_ALIASES.get(suite, suite)
    if suite not in SUITES:
        hint = difflib.get_close_matches(suite, SUITES, n=1)
        raise ValueError(f"unknown suite {suite!r} in task name {name!r}"
                         + (f"; did you mean {hint[0]!r}?" if hint else f"; available: {', '.join(SUITES)}"))
    if task.isdigit():
        tasks = suite_tasks(suite)
        if int(task) >= len(tasks):
            raise ValueError(f"task index {task} out of range for {suite} (0..{len(tasks) - 1})")
        return tasks[int(task)]
    key = f"{suite}/{task.strip().replace(' ', '_')}"
    if key in TASKS:
        return TASKS[key]
    for t in suite_tasks(suite):      # libero_10: the eval prompt form (file name without the SCENEk_ prefix)
        if t.scene_id and t.name == f"{t.scene_id}_{key.split('/', 1)[1]}":
            return t
    names = [t.name for t in suite_tasks(suite)]
    hint = difflib.get_close_matches(task.replace(" ", "_"), names, n=1, cutoff=0.3)
    raise ValueError(f"unknown task {name!r}" + (f"; did you mean '{suite}/{hint[0]}'?" if hint else "")
                     + f" ({len(names)} tasks in {suite}; use '{suite}/<index>' or list_tasks('{suite}'))")


def select_tasks(suite: str, spec: str) -> tuple[str, list]:
    """(full suite name, its TaskSpecs chosen by `spec`: comma-separated indices, '' = all); ValueError naming
    --suite or --tasks (the CLIs' flags)."""
    try:
        suite = canonical_suite(suite)
    except ValueError as e:
        raise ValueError(f"--suite: {e}") from None
    tasks = suite_tasks(suite)
    parts = [p.strip() for p in spec.split(",") if p.strip()]
    bad = [p for p in parts if not (p.isdigit() and int(p) < len(tasks))]
    if bad:
        raise ValueError(f"--tasks: {bad[0]!r} is not a task index of {suite} (0..{len(tasks) - 1})")
    return suite, [tasks[int(p)] for p in parts] if parts else tasks
