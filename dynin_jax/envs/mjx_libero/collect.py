"""Scripted-expert demos of one task as `Demo` records (both cameras, 7-D actions, proprio, instruction, success).

Episode i of a task starts from the task's stored initial state i (LIBERO's protocol; init='random': from a
fresh layout whose seed no stored state used, `tasks.init_states.demo_seed`), ends at the first step whose goal
holds (LIBERO's demos stop there) or at the suite's step limit. Writing them to disk is the data side's job
(`dynin_jax.data.demo_shards`; CLI: `python -m dynin_jax.recipes.collect_demos`).
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from .env import make
from .experts.expert import Expert
from .physics.controller import env_actions_from_standard, standard_from_env_actions
from .tasks.init_states import demo_seed


@dataclasses.dataclass
class Demo:
    """agentview, wrist: uint8[T+1, H, W, 3]; actions: float32[T, 7] (LIBERO: gripper +1 closes);
    state: float32[T+1, 8] (eef pos, eef axis-angle, 2 finger joints); joint_pos: float32[T+1, 7].
    init_id: the stored initial state it started from (-1: a fresh layout); index: the demo's number within
    its task; seed: the layout's seed under init='random' (tasks.init_states.demo_seed; -1 for stored states)."""
    suite: str
    task: str
    instruction: str
    init_id: int
    success: bool
    agentview: np.ndarray
    wrist: np.ndarray
    actions: np.ndarray
    state: np.ndarray
    joint_pos: np.ndarray
    index: int = -1
    seed: int = -1

    def __post_init__(self):
        t = self.actions.shape[0]
        for name in ("agentview", "wrist", "state", "joint_pos"):
            v = getattr(self, name)
            if v.shape[0] != t + 1:
                raise ValueError(f"Demo.{name} has {v.shape[0]} rows for {t} actions; expected T+1 = {t + 1}")
        if self.actions.ndim != 2 or self.actions.shape[1] != 7:
            raise ValueError(f"Demo.actions must be float32[T, 7], got {self.actions.shape}")

    @property
    def source(self) -> str:
        return f"mjx_{self.suite}"

    def standard_actions(self) -> np.ndarray:
        """float32[T+1, 7]: LIBERO deltas unchanged, gripper mapped to [0, 1] (1 = open); a final no-op."""
        a = standard_from_env_actions(self.actions)
        last = np.zeros((1, 7), np.float32)
        last[0, 6] = a[-1, 6] if len(a) else 1.0
        return np.concatenate([a, last], 0)

    @classmethod
    def from_standard_actions(cls, standard: np.ndarray, **fields) -> Demo:
        """The inverse of `standard_actions`: a Demo from common-interface actions float[T+1, 7] (the final no-op
        row dropped) and the other fields."""
        return cls(actions=env_actions_from_standard(standard[:-1]), **fields)


def collect_task(task_name: str, episodes: int, *, num_envs: int, image_size: int, backend: str = "c",
                 impl: str = "jax", only_success: bool = False, progress=None, renderer: str = "auto",
                 init: str = "fixed"):
    """Yields Demo records of one task: init='fixed' starts demo i from stored state i (i < 50); init='random'
    from a fresh layout of the same placement regions, sampled from `init_states.demo_seed(task, i)` (no stored
    state's seed). backend='mjx' with impl='warp', or backend='c' with renderer='warp', render with the MJX-Warp
    batch renderer (GPU machines without OpenGL)."""
    if init not in ("fixed", "random"):
        raise ValueError(f"init={init!r}; expected 'fixed' (stored states) or 'random' (fresh layouts)")
    env = None
    for start in range(0, episodes, num_envs):
        ids = np.arange(start, min(start + num_envs, episodes))
        if env is None or env.num_envs != len(ids):
            kw = {"impl": impl} if backend == "mjx" else {}
            if renderer != "auto":
                kw["renderer"] = renderer
            env = make(task_name, num_envs=len(ids), backend=backend, init=init, **kw,
                       cameras=("agentview", "robot0_eye_in_hand"), image_size=image_size)
            expert = Expert(env)
        if init == "fixed":
            seeds = np.full(len(ids), -1)
            state = env.reset(jax.random.split(jax.random.key(0), len(ids)), init_ids=ids)
        else:
            seeds = np.asarray([demo_seed(env.task, int(i)) for i in ids])
            state = env.reset(jax.vmap(jax.random.key)(jax.numpy.asarray(seeds, jax.numpy.uint32)))
        es = expert.reset(state)
        obs = env.observe(state)
        frames, acts = [], []
        for _ in range(env.max_steps):
            action, es = expert.act(state, es)
            frames.append({k: np.asarray(obs[k]) for k in ("agentview_image", "robot0_eye_in_hand_image", "state",
                                                            "robot0_joint_pos")})
            acts.append(np.asarray(action))
            state, obs, _, done, _ = env.step(state, action)
            if np.all(np.asarray(done)):
                break
        frames.append({k: np.asarray(obs[k]) for k in frames[0]})
        t_end = np.asarray(state.t)
        success = np.asarray(state.success)
        for j, init_id in enumerate(ids):
            if progress is not None:
                progress.update(1)
            if only_success and not success[j]:
                continue
            T = int(t_end[j])
            yield Demo(suite=env.task.suite, task=env.task.name, instruction=env.instruction,
                       init_id=int(init_id) if init == "fixed" else -1, index=int(init_id), seed=int(seeds[j]),
                       success=bool(success[j]),
                       agentview=np.stack([f["agentview_image"][j] for f in frames[:T + 1]]),
                       wrist=np.stack([f["robot0_eye_in_hand_image"][j] for f in frames[:T + 1]]),
                       actions=np.stack([a[j] for a in acts[:T]]).astype(np.float32),
                       state=np.stack([f["state"][j] for f in frames[:T + 1]]).astype(np.float32),
                       joint_pos=np.stack([f["robot0_joint_pos"][j] for f in frames[:T + 1]]).astype(np.float32))
