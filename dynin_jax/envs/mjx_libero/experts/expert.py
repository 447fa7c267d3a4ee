"""The expert of a task: the skills its goal needs, in order (`plan_skills`), run one per env; an env moves to its next
skill when the current one reports done (LIBERO-Long's two-stage tasks)."""

from __future__ import annotations

from typing import Any

import flax.struct
import jax
import numpy as np

from .. import xp as xpl
from ..scene import objects as obj_lib
from .fixture_skills import DoorSkill, DrawerSkill, KnobSkill, PushSkill
from .pick_place import PickPlace

GOAL_BOWL_ASIDE = (-0.17, 0.06)   # libero_goal: free table spot outside the opened top drawer


@flax.struct.dataclass
class ExpertState:
    stage: Any        # int32[N] index of the active skill
    skills: Any       # tuple of per-skill states

    @property
    def phase(self):
        """Phase of the active skill (int32[N]), for logging."""
        xp = xpl.namespace(self.stage)
        out = xp.zeros_like(self.stage)
        for k, sk in enumerate(self.skills):
            out = xp.where(self.stage == k, sk.phase, out)
        return out


def plan_skills(env) -> list:
    """Skills that achieve the task's goal, in order: Turnon first, Close last, a closed drawer opened
    before something is put in it, two objects one after the other."""
    task = env.task
    init_on = {p.args[0] for p in task.init if p.name == "Turnon"}
    init_open = {p.args[0] for p in task.init if p.name == "Open"}
    order = {"turnon": 0, "open": 1, "on": 2, "in": 2, "close": 3}
    goal = sorted(task.goal, key=lambda p: order.get(p.name.lower(), 2))
    skills, n_on_same = [], {}
    for p in goal:
        kind = p.name.lower()
        if kind == "turnon":
            if p.args[0] not in init_on:
                skills.append(KnobSkill(env, p.args[0]))
        elif kind == "open":
            skills.append(DrawerSkill(env, p.args[0], close=False))
        elif kind == "close":
            if any(p.args[0] == f for f, t, _ in task.fixtures if t == "microwave"):
                skills.append(DoorSkill(env, p.args[0]))
            else:
                skills.append(DrawerSkill(env, p.args[0], close=True))
        elif kind == "in":
            obj, site = p.args
            is_drawer = any(site.startswith(f + "_") and "cabinet" in t for f, t, _ in task.fixtures)
            if is_drawer and site not in init_open:
                if task.suite == "libero_goal":   # the opened top drawer overhangs the bowl: move it aside first
                    skills.append(PickPlace(env, obj, None, point=GOAL_BOWL_ASIDE))
                skills.append(DrawerSkill(env, site, close=False))
            skills.append(PickPlace(env, obj, site, "In"))
        elif kind == "on":
            obj, dest = p.args
            if dest.startswith(task.workspace + "_") and obj_lib.ASSETS[dict(task.objects)[obj]][0].kind == "plate":
                skills.append(PushSkill(env, obj, dest))
                continue
            offset = (0.0, 0.0, 0.0)
            same = [q for q in task.goal if q.name == "On" and q.args[1] == dest]
            if len(same) > 1:           # two objects on one site (both moka pots): side by side
                k = n_on_same.get(dest, 0)
                n_on_same[dest] = k + 1
                offset = (0.0, (-0.045, 0.045)[k], 0.0)
            skills.append(PickPlace(env, obj, dest, "On", place_offset=offset))
        else:
            raise ValueError(f"{task.full_name}: no skill for goal predicate {p}")
    return skills


def _where_tree(mask, a, b):
    xp = xpl.namespace(mask)

    def pick(x, y):
        m = mask.reshape(mask.shape + (1,) * (x.ndim - 1))
        return xp.where(m, x, y)
    return jax.tree.map(pick, a, b)


class Expert:
    """expert = Expert(env); es = expert.reset(state); action, es = expert.act(state, es)."""

    def __init__(self, env, skills=None):
        self.env = env
        self.skills = list(skills) if skills is not None else plan_skills(env)
        if not self.skills:
            raise ValueError(f"{env.task.full_name}: nothing to do for goal {env.task.goal}")

    @property
    def plan(self):
        """The first pick-and-place plan (kept for callers of the single-skill expert)."""
        return next(s.plan for s in self.skills if isinstance(s, PickPlace))

    def reset(self, state) -> ExpertState:
        xp = xpl.namespace(state.ro.xpos)
        n = state.ro.xpos.shape[0]
        return ExpertState(stage=xp.zeros((n,), xp.int32), skills=tuple(sk.reset(state) for sk in self.skills))

    def act(self, state, es: ExpertState):
        """-> (actions float32[N, 7], new ExpertState)."""
        xp = xpl.namespace(state.ro.xpos)
        stage = es.stage
        actions, new_states, dones = None, [], []
        for k, sk in enumerate(self.skills):
            a, st, done = sk.act(state, es.skills[k])
            active = stage == k
            actions = a if actions is None else xp.where(active[:, None], a, actions)
            new_states.append(_where_tree(active, st, es.skills[k]))
            dones.append(done & active)
        last = len(self.skills) - 1
        adv = xp.zeros_like(stage, dtype=bool)
        for k in range(last):
            adv = adv | dones[k]
        nxt = xp.where(adv, xp.minimum(stage + 1, last), stage).astype(xp.int32)
        for k in range(1, len(self.skills)):         # a skill starts from the state it is entered in
            entering = (nxt == k) & (stage != k)
            new_states[k] = _where_tree(entering, self.skills[k].reset(state), new_states[k])
        return actions, es.replace(stage=nxt, skills=tuple(new_states))


def rollout(env, state, expert: Expert | None = None, max_steps: int | None = None, record=None):
    """Runs the expert until every env is done; returns (final state, per-step records list).

    record(state, obs, action) -> dict is called before each step (obs from the previous step).
    """
    expert = expert or Expert(env)
    es = expert.reset(state)
    obs = env.observe(state)
    frames = []
    for _ in range(max_steps or env.max_steps):
        action, es = expert.act(state, es)
        if record is not None:
            frames.append(record(state, obs, action))
        state, obs, _, done, _ = env.step(state, action)
        if bool(np.all(np.asarray(done))):
            break
    return state, frames
