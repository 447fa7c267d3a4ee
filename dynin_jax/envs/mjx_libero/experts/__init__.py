"""Scripted experts from privileged state (batched), for all four suites: the package's public face.

An expert is a sequence of skills derived from the task's goal (`plan_skills`): pick-and-place, drawer
pull/push, knob turn, object push, door close. Each skill is a small phase machine written against
arrays (numpy for the C backend, jax.numpy under jit); `Expert` runs one skill per env.

    expert = Expert(env); es = expert.reset(state); action, es = expert.act(state, es)

    geometry.py        the tool's reset orientation, yaw helpers, hand dimensions
    pick_place.py      PickPlace (rim, top and handle grasps; drawers, containers, the microwave)
    fixture_skills.py  DrawerSkill, KnobSkill, PushSkill, DoorSkill
    expert.py          plan_skills, Expert, rollout
    evaluate.py        expert success on the stored initial states; the CLI (`python -m ...mjx_libero.experts`)
"""

from .evaluate import evaluate, main
from .expert import Expert, ExpertState, plan_skills, rollout
from .fixture_skills import DoorSkill, DrawerSkill, KnobSkill, PushSkill, SkillState
from .pick_place import PHASES, ExpertPlan, PickPlace, PickPlaceState

__all__ = ["PHASES", "DoorSkill", "DrawerSkill", "Expert", "ExpertPlan", "ExpertState", "KnobSkill", "PickPlace",
           "PickPlaceState", "PushSkill", "SkillState", "evaluate", "main", "plan_skills", "rollout"]
