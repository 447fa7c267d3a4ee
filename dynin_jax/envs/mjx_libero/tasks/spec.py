"""What a LIBERO task is: BDDL predicates, placement regions and the task record, and the suites' names and step
limits (reference/libero_tasks.md section 2). The 40 tasks themselves are in suites.py."""

from __future__ import annotations

import dataclasses

SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10")
SUITE_ALIASES = {"spatial": "libero_spatial", "object": "libero_object", "goal": "libero_goal", "long": "libero_10"}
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
    scene: str                # 'tabletop' | 'floor' | 'kitchen' | 'living_room' | 'study' (scene.SCENES)
    workspace: str            # 'main_table' | 'floor' | 'kitchen_table' | 'living_room_table' | 'study_table'
    objects: tuple            # ((instance, type), ...) movable objects, BDDL order
    fixtures: tuple           # ((instance, type, region_name), ...)
    regions: dict             # region name -> Region (workspace-local names, e.g. 'plate_region')
    init: tuple               # Pred tuple (On/In placements in placement order)
    init_joints: tuple        # ((joint name, (lo, hi)), ...) fixture joints not at 0
    goal: tuple               # Pred tuple
    max_steps: int
    scene_id: str = ""        # LIBERO scene file prefix (libero_10), e.g. 'KITCHEN_SCENE3'

    @property
    def full_name(self) -> str:
        return f"{self.suite}/{self.name}"


def parse_preds(text: str) -> tuple:
    """'(On a b) (Open c)' (BDDL, verbatim) -> (Pred('On', ('a', 'b')), Pred('Open', ('c',)))."""
    out = []
    for chunk in text.replace("(And", "").split("("):
        chunk = chunk.strip().rstrip(")").strip()
        if chunk:
            name, *args = chunk.split()
            out.append(Pred(name, tuple(args)))
    return tuple(out)


def fixtures_from_init(init, fixture_types, workspace):
    """Fixture (instance, type, region) triples from the verbatim `(On fixture_N <workspace>_<region>)` lines."""
    out = []
    for p in init:
        if p.name == "On" and p.args[0].rsplit("_", 1)[0] in fixture_types:
            out.append((p.args[0], p.args[0].rsplit("_", 1)[0], p.args[1][len(workspace) + 1:]))
    return tuple(out)


def init_joints_from(init, fixtures):
    """Fixture joint starting ranges from init `(Open x)` / `(Turnon x)` (libero_tasks.md section 5 samplers)."""
    part_joint = {"top_region": "top_level", "middle_region": "middle_level", "bottom_region": "bottom_level"}
    out = []
    for p in init:
        if len(p.args) != 1:
            continue
        (x,) = p.args
        inst = next(f for f, _, _ in fixtures if x == f or x.startswith(f + "_"))
        ftype = next(t for f, t, _ in fixtures if f == inst)
        if p.name == "Open" and "cabinet" in ftype:
            out.append((f"{inst}_{part_joint[x[len(inst) + 1:]]}", (-0.16, -0.14)))
        elif p.name == "Open" and "microwave" in ftype:
            out.append((f"{inst}_microjoint", (-2.094, -1.3)))
        elif p.name == "Turnon":
            out.append((f"{inst}_button", (0.5, 2.1)))
        else:
            raise ValueError(f"no initial joint range for {p}")
    return tuple(out)
