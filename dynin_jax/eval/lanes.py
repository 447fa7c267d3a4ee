"""Worker side of an evaluation: a *lane* is one batched environment that runs one unit (task x condition)
at a time, in waves of `lane_size` episodes (wave w = initial states w*lane_size ...; the last wave is
padded with repeated states whose results are dropped).

Two ways to drive a lane:
  * closed loop (`run_unit`): a built-in agent (scripted expert, uniform random) acts inside the worker;
  * remote policy (`start_unit` / `execute`): the worker returns images, the main process queries the
    policy for a whole group of lanes and sends back the chunk to execute (receding horizon).

A lane never moves between threads/processes: MuJoCo's EGL renderer contexts are thread-affine.
"""

from __future__ import annotations

import dataclasses
import os
import time
import zlib
from typing import Any, Callable

import numpy as np

from dynin_jax.eval import video as video_lib

CAMERA = "agentview"
LOCAL_AGENTS = ("expert", "random")


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """Everything a worker needs (picklable: sent to worker processes)."""

    env_factory: Callable[..., Any]
    lane_size: int
    episodes: int
    backend: str = "c"
    image_size: int = 128
    needs_images: bool = False       # remote policies see agentview images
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
    import jax
    base = jax.random.fold_in(jax.random.key(seed), unit_hash(unit_key))
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(np.asarray(ids, np.uint32))


def instruction_for(env, task, track: str | None) -> str:
    fn = getattr(env, "instruction_for", None)
    if callable(fn):
        return fn(track) if track is not None else fn()
    if track is not None:
        from dynin_jax.envs.mjx_libero import instructions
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

    # -- unit / wave lifecycle ------------------------------------------------------------------
    def _begin_unit(self, unit):
        s = self.spec
        kw: dict[str, Any] = {"backend": s.backend}
        record = s.videos > 0
        if s.needs_images or record:
            kw.update(cameras=(CAMERA,), image_size=s.image_size)
        if unit.condition.perturb:
            from dynin_jax.envs.mjx_libero import perturb
            kw["perturb"] = perturb.parse_perturb(unit.condition.perturb)
        self.env = s.env_factory(unit.task_name, s.lane_size, **kw)
        self.unit = unit
        self.t0 = time.perf_counter()
        self.waves = [np.arange(a, min(a + s.lane_size, s.episodes)) for a in range(0, s.episodes, s.lane_size)]
        self.wave = -1
        self.results: dict[int, tuple[bool, int]] = {}
        self.videos: list[str] = []
        self.saved = [0, 0]            # videos written so far: successes, failures
        self.env_steps = 0
        self.instruction = instruction_for(self.env, self.env.task, unit.condition.track)

    def _start_wave(self):
        s = self.spec
        self.wave += 1
        ids = self.waves[self.wave]
        self.n_real = len(ids)
        padded = np.resize(ids, s.lane_size).astype(np.int32)
        self.ids = padded
        keys = episode_keys(s.seed, self.unit.key, padded)
        self.state = self.env.reset(keys, init_ids=padded)
        self.instructions = env_instructions(self.env, self.state, self.unit.condition.track, self.instruction)
        self.recording = s.videos > 0 and min(self.saved) < s.videos
        self.frames = []
        self.obs = None
        if self.recording or s.needs_images:
            self.obs = self.env.observe(self.state)
        if self.recording:
            self.frames.append(np.asarray(self.obs[f"{CAMERA}_image"]))
        if s.local_agent == "expert":
            from dynin_jax.envs.mjx_libero.experts import Expert
            if getattr(self, "_expert_env", None) is not self.env:
                self._expert, self._expert_env = Expert(self.env), self.env
            self.es = self._expert.reset(self.state)
        elif s.local_agent == "random":
            self.rng = np.random.default_rng([s.seed, unit_hash(self.unit.key), self.wave])

    def _step(self, actions, render: bool):
        self.state, obs, _, done, info = self.env.step(self.state, actions, render=render or self.recording)
        self.env_steps += self.spec.lane_size
        if self.recording:
            self.frames.append(np.asarray(obs[f"{CAMERA}_image"]))
        return np.asarray(done)

    def _wave_done(self) -> bool:
        return bool(np.all(np.asarray(self.state.done)))

    def _finish_wave(self):
        success = np.asarray(self.state.success)
        t = np.asarray(self.state.t)
        outcomes = []
        for j in range(self.n_real):
            ep = int(self.ids[j])
            self.results[ep] = (bool(success[j]), int(t[j]))
            outcomes.append((ep, bool(success[j])))
        if self.recording:
            frames = np.stack(self.frames)            # [T+1, N, H, W, 3]
            chosen = video_lib.select(outcomes, self.spec.videos, *self.saved)
            for ep, ok in chosen:
                j = int(np.where(self.ids[: self.n_real] == ep)[0][0])
                path = os.path.join(self.spec.video_dir, self.unit.key, video_lib.video_name(ep, ok))
                video_lib.write_mp4(path, frames[: int(t[j]) + 1, j], self.spec.video_fps)
                self.videos.append(os.path.relpath(path, os.path.dirname(self.spec.video_dir)))
                self.saved[0 if ok else 1] += 1
        self.frames = []
        return self.n_real

    def _unit_result(self) -> dict:
        u = self.unit
        eps = [{"init_id": ep, "success": ok, "steps": st} for ep, (ok, st) in sorted(self.results.items())]
        res = {"key": u.key, "suite": u.suite, "task": u.index, "condition": u.condition.name,
               "name": getattr(self.env.task, "name", u.task_name), "instruction": self.instruction,
               "max_steps": int(self.env.max_steps), "episodes": eps, "videos": sorted(self.videos),
               "env_steps": int(self.env_steps), "wall_s": round(time.perf_counter() - self.t0, 3)}
        self.unit = None
        return res

    # -- closed loop ----------------------------------------------------------------------------
    def run_unit(self, unit) -> dict:
        if self.spec.local_agent not in LOCAL_AGENTS:
            raise ValueError(f"run_unit needs a built-in agent {LOCAL_AGENTS}, got {self.spec.local_agent!r}")
        self._begin_unit(unit)
        for _ in self.waves:
            self._start_wave()
            for _ in range(int(self.env.max_steps)):
                if self.spec.local_agent == "expert":
                    actions, self.es = self._expert.act(self.state, self.es)
                else:
                    actions = self.rng.uniform(-1.0, 1.0, (self.spec.lane_size, 7)).astype(np.float32)
                if np.all(self._step(np.asarray(actions, np.float32), render=False)):
                    break
            self._finish_wave()
        return self._unit_result()

    # -- remote policy --------------------------------------------------------------------------
    def _query_msg(self, new_wave: bool, finished: int = 0, result=None) -> dict:
        images = None
        if result is None and self.spec.needs_images:
            images = np.asarray(self.obs[f"{CAMERA}_image"])
        return {"images": images, "instructions": self.instructions, "new_wave": new_wave,
                "episodes_finished": finished, "unit_result": result}

    def start_unit(self, unit) -> dict:
        self._begin_unit(unit)
        self._start_wave()
        return self._query_msg(new_wave=True)

    def execute(self, chunk) -> dict:
        """chunk: float32[lane_size, k, 7] -> the next query's message (a new wave, or the unit's result)."""
        chunk = np.asarray(chunk, np.float32)
        k = chunk.shape[1]
        for i in range(k):
            done = self._step(chunk[:, i], render=False)
            if np.all(done):
                break
        if not self._wave_done():
            if self.spec.needs_images:
                self.obs = self.env.observe(self.state) if not self.recording else {
                    f"{CAMERA}_image": self.frames[-1]}
            return self._query_msg(new_wave=False)
        finished = self._finish_wave()
        if self.wave + 1 < len(self.waves):
            self._start_wave()
            return self._query_msg(new_wave=True, finished=finished)
        return self._query_msg(new_wave=False, finished=finished, result=self._unit_result())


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
