"""Fakes with known outcomes for the evaluation harness (tests, CPU benchmarks): no MuJoCo compile.

FakeEnv: episode `i` of task `k` is *good* when (i + 2k + suite offset) % 3 != 0. The agentview image
carries 8 x the episode's id and its goodness in its top-left 8x8 block; an episode succeeds at the step where the
executed actions have had dim 0 > 0 `need(i) = 2 + i % 4` times; otherwise it ends at `max_steps`.
FakePolicy reads the image and pushes dim 0 up only for good episodes, so success of episode i is
exactly `good(i)` and its length exactly `need(i)`; query metrics are constants. Conditions: under any
perturbation only odd episodes can be good; the policy gives up (never pushes) on an instruction of
the 'indirect' track.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from dynin_jax.inference.policy import ExecutionSettings

SUITE_OFFSET = {"libero_spatial": 0, "libero_object": 1, "libero_goal": 2, "libero_10": 0}


def good(suite: str, task: int, episode: int) -> bool:
    return (episode + 2 * task + SUITE_OFFSET.get(suite, 0)) % 3 != 0


def need(episode: int) -> int:
    return 2 + episode % 4


@dataclasses.dataclass
class FakeState:
    t: np.ndarray
    done: np.ndarray
    success: np.ndarray
    init_id: np.ndarray
    pushes: np.ndarray


@dataclasses.dataclass(frozen=True)
class FakeTask:
    suite: str
    index: int
    name: str
    instruction: str


class FakeEnv:
    def __init__(self, task_name: str, num_envs: int, *, cameras=(), image_size=16, max_steps=12,
                 step_sleep_s=0.0, perturb=None, backend="c", impl="jax"):
        suite, idx = task_name.split("/")
        self.task = FakeTask(suite, int(idx), f"fake_{suite}_{idx}", f"fake task {idx} of {suite}")
        self.instruction = self.task.instruction
        self.num_envs, self.max_steps, self.cameras = num_envs, max_steps, tuple(cameras)
        self.size = int(image_size)
        self.step_sleep_s = step_sleep_s
        self.perturb = perturb
        self.resets = 0

    def instruction_for(self, track=None):
        return self.instruction if track is None else f"{self.instruction} [{track}]"

    def good(self, i: int) -> bool:
        ok = good(self.task.suite, self.task.index, i)
        return ok and (i % 2 == 1 if self.perturb else True)

    def reset(self, keys, init_ids=None):
        ids = np.asarray(init_ids, np.int32)
        if ids.shape != (self.num_envs,):
            raise ValueError(f"init_ids must be {self.num_envs} ints, got {ids.shape}")
        self.resets += 1
        n = self.num_envs
        return FakeState(t=np.zeros(n, np.int32), done=np.zeros(n, bool), success=np.zeros(n, bool),
                         init_id=ids, pushes=np.zeros(n, np.int32))

    def reset_slots(self, state, keys, init_ids, mask):
        """Fresh episodes in the slots where mask is set (Env.reset_slots); the others keep their state."""
        m = np.asarray(mask, bool)
        fresh = self.reset(keys, init_ids=init_ids)
        return FakeState(**{f.name: np.where(m, getattr(fresh, f.name), getattr(state, f.name))
                            for f in dataclasses.fields(FakeState)})

    def observe(self, state) -> dict:
        obs = {"state": np.zeros((self.num_envs, 8), np.float32)}
        if self.cameras:
            img = np.zeros((self.num_envs, self.size, self.size, 3), np.uint8)
            b = min(8, self.size)     # a block, so the values survive video compression
            img[:, :b, :b, 0] = (8 * state.init_id % 256)[:, None, None]
            img[:, :b, :b, 1] = np.array([255 * self.good(int(i)) for i in state.init_id])[:, None, None]
            img[:, :b, :b, 2] = np.minimum(state.t, 255)[:, None, None]
            obs["agentview_image"] = img
        return obs

    def step(self, state, actions, render: bool = True):
        a = np.asarray(actions, np.float32)
        if a.shape != (self.num_envs, 7):
            raise ValueError(f"actions must be [{self.num_envs}, 7], got {a.shape}")
        if self.step_sleep_s:
            time.sleep(self.step_sleep_s)
        live = ~state.done
        pushes = state.pushes + (live & (a[:, 0] > 0)).astype(np.int32)
        success = state.success | (live & (pushes >= np.array([need(int(i)) for i in state.init_id])))
        t = state.t + live.astype(np.int32)
        done = state.done | success | (t >= self.max_steps)
        reward = (success & ~state.success).astype(np.float32)
        new = FakeState(t=t, done=done, success=success, init_id=state.init_id, pushes=pushes)
        return new, self.observe(new), reward, done, {"success": success, "t": t}


class FakeEnvFactory:
    """Picklable factory; `fail_after=k` raises on the (k+1)-th env it builds (a simulated crash)."""

    def __init__(self, max_steps=12, step_sleep_s=0.0, fail_after=None):
        self.max_steps, self.step_sleep_s, self.fail_after = max_steps, step_sleep_s, fail_after
        self.made = 0

    def __call__(self, task_name, num_envs, **kw):
        if self.fail_after is not None and self.made >= self.fail_after:
            raise RuntimeError(f"simulated crash before building env #{self.made + 1}")
        self.made += 1
        return FakeEnv(task_name, num_envs, max_steps=self.max_steps, step_sleep_s=self.step_sleep_s, **kw)


class FakePolicy:
    """act(images uint8[N, H, W, 3], instructions) -> float32[N, horizon, 7]: dim 0 = +1 for good episodes."""

    def __init__(self, horizon=3, execute_steps=0, image_size=16, query_ms=12.5, evals=4.0, sleep_s=0.0):
        self.horizon, self.image_size = horizon, image_size
        self.execution = ExecutionSettings(execute_steps=execute_steps)
        self.query_ms, self.evals, self.sleep_s = query_ms, evals, sleep_s
        self.last_metrics: dict = {}
        self.calls = 0
        self.resets: list = []

    def reset(self, envs=None):
        self.resets.append(None if envs is None else np.asarray(envs).tolist())

    def act(self, images, instructions):
        images = np.asarray(images)
        if len(instructions) != len(images):
            raise ValueError("one instruction per image")
        empty = [i for i, t in enumerate(instructions) if not t]
        if empty:  # as Policy.act (layouts.instruction_span): every row needs text, idle rows included
            raise ValueError(f"instructions {empty[:5]} are empty")
        if self.sleep_s:
            time.sleep(self.sleep_s)
        self.calls += 1
        out = np.zeros((len(images), self.horizon, 7), np.float32)
        push = (images[:, 0, 0, 1] > 127) & np.array(["[indirect]" not in t for t in instructions])
        out[:, :, 0] = np.where(push, 1.0, -1.0)[:, None]
        out[:, :, 6] = -1.0
        self.last_metrics = {"query_ms": self.query_ms, "evals_per_chunk": self.evals,
                             "effective_tps": 35 / (self.query_ms / 1e3), "ms_per_action": self.query_ms / self.horizon}
        return out
