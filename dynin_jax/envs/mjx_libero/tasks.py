"""LIBERO-Spatial and LIBERO-Object task definitions (reference/libero_tasks.md section 2).

Instructions are the eval prompts (file-name form); `language` is the BDDL `(:language ...)`; goals are
the BDDL `(:goal (And ...))` lists; regions are the BDDL `(:ranges ...)` in the workspace frame.
"""

from __future__ import annotations

import dataclasses
import difflib

SUITES = ("libero_spatial", "libero_object")
# OpenVLA's per-suite limits (after LIBERO's 10 no-op wait steps, which the stored initial states include).
MAX_STEPS = {"libero_spatial": 220, "libero_object": 280, "libero_goal": 300, "libero_10": 520}


@dataclasses.dataclass(frozen=True)
class Pred:
    """One BDDL goal/init predicate, e.g. Pred('On', ('akita_black_bowl_1', 'plate_1'))."""
    name: str
    args: tuple


@dataclasses.dataclass(frozen=True)
class Region:
    """Table/floor region (x0, y0, x1, y1) in the workspace frame, with a yaw range."""
    x0: float
    y0: float
    x1: float
    y1: float
    yaw: tuple = (0.0, 0.0)

    @property
    def centre(self):
        return (0.5 * (self.x0 + self.x1), 0.5 * (self.y0 + self.y1))

    @property
    def half(self):
        return (0.5 * (self.x1 - self.x0), 0.5 * (self.y1 - self.y0))


@dataclasses.dataclass(frozen=True, eq=False)  # identity hash: tasks are registry singletons
class TaskSpec:
    suite: str
    index: int
    name: str                 # LIBERO file name (no .bddl)
    instruction: str          # eval prompt (file name with spaces)
    language: str             # BDDL :language
    scene: str                # 'tabletop' | 'floor'
    workspace: str            # 'main_table' | 'floor'
    objects: tuple            # ((instance, type), ...) movable objects, BDDL order
    fixtures: tuple           # ((instance, type, region_name), ...)
    regions: dict             # region name -> Region (workspace-local names, e.g. 'plate_region')
    init: tuple               # Pred tuple (On/In placements in placement order)
    init_joints: tuple        # ((joint name, (lo, hi)), ...) fixture joints not at 0
    goal: tuple               # Pred tuple
    max_steps: int

    @property
    def full_name(self) -> str:
        return f"{self.suite}/{self.name}"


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


TASKS: dict[str, TaskSpec] = {t.full_name: t for t in _spatial_tasks() + _object_tasks()}


def suite_tasks(suite: str) -> list[TaskSpec]:
    """The suite's 10 tasks in LIBERO's order (task_order_index 0)."""
    if suite not in SUITES:
        raise ValueError(f"unknown suite {suite!r}; available: {', '.join(SUITES)}")
    return sorted((t for t in TASKS.values() if t.suite == suite), key=lambda t: t.index)


def get_task(name: str) -> TaskSpec:
    """'libero_spatial/<file name>' or 'libero_spatial/<index>' (spaces allowed instead of underscores)."""
    if not isinstance(name, str) or "/" not in name:
        raise ValueError(f"task name must look like '<suite>/<task>' (e.g. 'libero_spatial/0'), got {name!r}")
    suite, task = name.split("/", 1)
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
    names = [t.name for t in suite_tasks(suite)]
    hint = difflib.get_close_matches(task.replace(" ", "_"), names, n=1, cutoff=0.3)
    raise ValueError(f"unknown task {name!r}" + (f"; did you mean '{suite}/{hint[0]}'?" if hint else "")
                     + f" ({len(names)} tasks in {suite}; use '{suite}/<index>' or list_tasks('{suite}'))")
