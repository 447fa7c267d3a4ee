"""Worker side of an evaluation: a *lane* is one batched environment of `lane_size` slots that runs one unit
(task x condition) at a time. The unit's initial states 0 .. episodes-1 fill the slots in order; a slot whose
episode has ended is refilled with the next pending initial state at the next chunk boundary (every env step
for built-in agents, every executed chunk for a remote policy) until the unit's episodes are exhausted; then
finished slots idle until the lane's last episode ends (a unit with fewer episodes than slots pads the rest
with repeated states whose results are dropped). Episode reset keys depend on (seed, unit, initial-state id)
only, so an episode's outcome does not depend on the lane layout or on which slot runs it.

Two ways to drive a lane:
  * closed loop (`run_unit`): a built-in agent (scripted expert, uniform random) acts inside the worker;
  * remote policy (`start_unit` / `execute`): the worker returns images, the main process queries the
    policy for a whole group of lanes and sends back the chunk to execute (receding horizon). Each message
    names the slots whose episodes started since the last one (`reset_slots`): the policy forgets their
    per-env state (goal images) before the next query.

A lane never moves between threads/processes: MuJoCo's EGL renderer contexts are thread-affine.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import os
import time
import zlib
from typing import Any, Callable

import jax
import numpy as np

import dynin_jax.eval.video as video_lib
from dynin_jax.envs.mjx_libero import perturb
from dynin_jax.envs.mjx_libero import xp as xpl
from dynin_jax.envs.mjx_libero.experts import Expert
from dynin_jax.envs.mjx_libero.tasks import instructions

CAMERA = "agentview"
LOCAL_AGENTS = ("expert", "random")


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """Everything a worker needs (picklable: sent to worker processes)."""

    env_factory: Callable[..., Any]
    lane_size: int
    episodes: int
    backend: str = "c"
    impl: str = "jax"
    renderer: str = "auto"
    image_size: int = 128
    needs_images: bool = False       # remote policies see agentview images
    needs_proprio: bool = False      # ... and the robot state (obs['state'], 8-D) where they were trained with it
    local_agent: str | None = None   # 'expert' | 'random' (closed loop) or None (remote policy)
    execute_steps: int = 1
    seed: int = 0
    videos: int = 0
    video_dir: str | None = None
    video_fps: int = 20


def unit_hash(key: str) -> int:
    return zlib.crc32(key.encode()) & 0x7FFFFFFF


def episode_keys(seed: int, unit_key: str, ids: np.ndarray):
    """Per-episode reset keys: a function of (seed, unit, initial-state id) only, not of the lane layout."""
    base = jax.random.fold_in(jax.random.key(seed), unit_hash(unit_key))
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(np.asarray(ids, np.uint32))


def instruction_for(env, task, track: str | None) -> str:
    fn = getattr(env, "instruction_for", None)
    if callable(fn):
        return fn(track) if track is not None else fn()
    if track is not None:
        return instructions.get(task, track)
    return env.instruction


def env_instructions(env, state, track: str | None, default: str) -> list[str]:
    """One instruction per env: the track's paraphrase, or the env's (per-env language perturbation draws)."""
    fn = getattr(env, "instructions", None)
    if track is None and callable(fn):
        return [str(x) for x in fn(state)]
    return [default] * env.num_envs


class Lane:
    def __init__(self, spec: RunSpec, lane_id: int):
        self.spec, self.id = spec, lane_id
        self.env = None
        self.unit = None

    # -- unit / slot lifecycle ------------------------------------------------------------------
    def _begin_unit(self, unit):
        s = self.spec
        kw: dict[str, Any] = {"backend": s.backend}
        if s.backend == "mjx":
            kw["impl"] = s.impl
        if s.needs_images or s.videos > 0:
            kw.update(cameras=(CAMERA,), image_size=s.image_size)
            if s.renderer != "auto":
                kw["renderer"] = s.renderer
        if unit.condition.perturb:
            kw["perturb"] = perturb.parse_perturb(unit.condition.perturb)
        self.env = s.env_factory(unit.task_name, s.lane_size, **kw)
        self.unit = unit
        self.t0 = time.perf_counter()
        n = s.lane_size
        self.pending = collections.deque(range(s.episodes))
        first = [self.pending.popleft() for _ in range(min(n, s.episodes))]
        self.ids = np.resize(np.asarray(first, np.int32), n).astype(np.int32)   # slot -> initial-state id
        self.active = np.zeros(n, bool)        # slot holds a real episode whose result is not recorded yet
        self.active[: len(first)] = True
        self.results: dict[int, tuple[bool, int]] = {}
        self.videos: dict[int, tuple[str, bool]] = {}   # episode -> (path, success) of mp4s written
        self.frames: list[list | None] = [None] * n      # per slot: frames of its episode (if it may need a video)
        self.env_steps = 0
        self.instruction = instruction_for(self.env, self.env.task, unit.condition.track)
        self.es = None
        self.rngs: list = [None] * n
        self.reset_pending: list[int] = []     # slots started since the last query message
        self.state = self.env.reset(episode_keys(s.seed, unit.key, self.ids), init_ids=self.ids)
        self._started(np.arange(n))

    def _may_need_video(self, ep: int, success: bool | None = None) -> bool:
        """Can episode `ep` (outcome unknown when None) still be among the first N successes / failures?"""
        n = self.spec.videos
        if n <= 0:
            return False
        kinds = (True, False) if success is None else (bool(success),)
        return any(sum(1 for e, (ok, _) in self.results.items() if e < ep and ok == k) < n for k in kinds)

    def _images(self):
        if self.images is None:
            self.images = np.asarray(self.env.observe(self.state)[f"{CAMERA}_image"])
        return self.images

    def _started(self, slots):
        """Per-slot setup of the episodes just reset in `slots` (agent state, instructions, first frame)."""
        s = self.spec
        self.images = None
        mask = np.zeros(s.lane_size, bool)
        mask[slots] = True
        self.instructions = env_instructions(self.env, self.state, self.unit.condition.track, self.instruction)
        if s.local_agent == "expert":
            if getattr(self, "_expert_env", None) is not self.env:
                self._expert, self._expert_env = Expert(self.env), self.env
            fresh = self._expert.reset(self.state)
            self.es = fresh if self.es is None or mask.all() else xpl.merge_rows(mask, fresh, self.es)
        elif s.local_agent == "random":
            for j in slots:   # per-episode streams: a function of (seed, unit, initial-state id) like the reset keys
                self.rngs[j] = np.random.default_rng([s.seed, unit_hash(self.unit.key), int(self.ids[j])])
        record = [j for j in slots if self.active[j] and self._may_need_video(int(self.ids[j]))]
        for j in slots:
            self.frames[j] = None
        if record:
            img = self._images()
            for j in record:
                self.frames[j] = [img[j].copy()]      # copies: a slot's frames do not pin whole batches
        self.reset_pending.extend(int(j) for j in slots)

    def _step(self, actions):
        live = self.active & ~np.asarray(self.state.done)
        rec = [j for j in np.flatnonzero(live) if self.frames[j] is not None]
        self.state, obs, _, done, info = self.env.step(self.state, actions, render=bool(rec))
        self.env_steps += self.spec.lane_size
        self.images = np.asarray(obs[f"{CAMERA}_image"]) if rec else None
        for j in rec:
            self.frames[j].append(self.images[j].copy())
        return np.asarray(done)

    def _boundary(self) -> int:
        """Chunk boundary: records the episodes that ended, refills their slots from the pending initial
        states; returns how many episodes ended."""
        s = self.spec
        done = np.asarray(self.state.done)
        success, t = np.asarray(self.state.success), np.asarray(self.state.t)
        ended = np.flatnonzero(self.active & done)
        for j in ended:
            ep, ok, steps = int(self.ids[j]), bool(success[j]), int(t[j])
            self.results[ep] = (ok, steps)
            self.active[j] = False
            frames, self.frames[j] = self.frames[j], None
            if frames is not None and self._may_need_video(ep, ok):
                path = os.path.join(s.video_dir, self.unit.key, video_lib.video_name(ep, ok))
                video_lib.write_mp4(path, np.stack(frames[: steps + 1]), s.video_fps)
                self.videos[ep] = (path, ok)
        free = np.flatnonzero(~self.active)[: len(self.pending)]
        if len(free):
            for j in free:
                self.ids[j] = self.pending.popleft()
            self.active[free] = True
            mask = np.zeros(s.lane_size, bool)
            mask[free] = True
            keys = episode_keys(s.seed, self.unit.key, self.ids)
            self.state = self.env.reset_slots(self.state, keys, self.ids, mask)
            self._started(free)
        return len(ended)

    def _unit_result(self) -> dict:
        u = self.unit
        chosen = set(video_lib.select([(e, ok) for e, (ok, _) in self.results.items()], self.spec.videos))
        for ep, (path, ok) in list(self.videos.items()):   # written while it could still be among the first N
            if (ep, ok) not in chosen:
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(path)
                del self.videos[ep]
        videos = [os.path.relpath(p, os.path.dirname(self.spec.video_dir)) for p, _ in self.videos.values()]
        eps = [{"init_id": ep, "success": ok, "steps": st} for ep, (ok, st) in sorted(self.results.items())]
        res = {"key": u.key, "suite": u.suite, "task": u.index, "condition": u.condition.name,
               "name": getattr(self.env.task, "name", u.task_name), "instruction": self.instruction,
               "max_steps": int(self.env.max_steps), "episodes": eps, "videos": sorted(videos),
               "env_steps": int(self.env_steps), "live_env_steps": int(sum(st for _, st in self.results.values())),
               "wall_s": round(time.perf_counter() - self.t0, 3)}
        self.unit = None
        self.state = self.es = self.images = None
        self.frames = []
        return res

    # -- closed loop ----------------------------------------------------------------------------
    def run_unit(self, unit) -> dict:
        if self.spec.local_agent not in LOCAL_AGENTS:
            raise ValueError(f"run_unit needs a built-in agent {LOCAL_AGENTS}, got {self.spec.local_agent!r}")
        self._begin_unit(unit)
        while self.active.any():
            if self.spec.local_agent == "expert":
                actions, self.es = self._expert.act(self.state, self.es)
            else:
                actions = np.stack([r.uniform(-1.0, 1.0, 7) for r in self.rngs])
            self._step(np.asarray(actions, np.float32))
            self._boundary()
        return self._unit_result()

    # -- remote policy --------------------------------------------------------------------------
    def _query_msg(self, finished: int = 0, result=None) -> dict:
        images = None
        if result is None and self.spec.needs_images:
            images = self._images()
        proprio = None
        if result is None and self.spec.needs_proprio:
            proprio = np.asarray(self.env.observe(self.state, render_images=False)["state"], np.float32)
        resets, self.reset_pending = self.reset_pending, []
        return {"images": images, "proprio": proprio, "instructions": self.instructions, "reset_slots": resets,
                "episodes_finished": finished, "unit_result": result}

    def start_unit(self, unit) -> dict:
        self._begin_unit(unit)
        return self._query_msg()

    def execute(self, chunk) -> dict:
        """chunk: float32[lane_size, k, 7] -> the next query's message (or the unit's result once its last
        episode has ended). Slots refilled at the end of the chunk are listed in the message's reset_slots."""
        chunk = np.asarray(chunk, np.float32)
        for i in range(chunk.shape[1]):
            if np.all(self._step(chunk[:, i])):
                break
        finished = self._boundary()
        if self.active.any():
            return self._query_msg(finished=finished)
        return self._query_msg(finished=finished, result=self._unit_result())


class WorkerCore:
    """The lanes of one worker (thread or process); methods are the worker's job types."""

    def __init__(self, spec: RunSpec, lane_ids):
        self.lanes = {int(i): Lane(spec, int(i)) for i in lane_ids}

    def run_unit(self, lane_id, unit):
        return self.lanes[lane_id].run_unit(unit)

    def start_unit(self, lane_id, unit):
        return self.lanes[lane_id].start_unit(unit)

    def execute(self, lane_id, chunk):
        return self.lanes[lane_id].execute(chunk)
