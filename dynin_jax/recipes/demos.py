"""Expert demos of the recipe: collection per task (envs/mjx_libero/collect.py + data/demo_shards.py), the
training source directory the shard pipeline reads, and frames for the tokenizer and offline metrics.

Layout under the recipe workdir:
    demos/<suite>/<task>.mcap        training demos (demos 0 .. E - h - 1, successful only)
    heldout/<suite>/<task>.mcap      held-out demos (demos E - h .. E - 1)
Demos start from fresh layouts (collect.init='random': seeds `init_states.demo_seed`, recorded per demo in the
shard metadata, disjoint from the 50 stored evaluation states' seeds), or from the stored states themselves
(init='fixed', LIBERO's demo protocol: then evaluation starts from states the demos started from).
    shards/<source>/<suite>__<task>.mcap -> ../../demos/<suite>/<task>.mcap   (relative links)
    shards/<source>/stats.json, manifest.json;  shards/pipeline.json (loader options, one-source mixture)
One source for all suites: the Stage-2 domain is LIBERO, and a checkpoint with one set of action
statistics is what `Policy.load` picks without being told a source.
"""

from __future__ import annotations

import dataclasses
import multiprocessing as mp
import os
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from dynin_jax.data import images as codec
from dynin_jax.data.demo_shards import DemoWriter
from dynin_jax.data.mcap_shards import ShardReader
from dynin_jax.data.stats import compute_shard_dir_stats, write_stats
from dynin_jax.envs.mjx_libero import collect, tasks
from dynin_jax.envs.mjx_libero.env import warm_warp_renderer
from dynin_jax.eval.worker_env import pin_worker_gpu, temporary_environ, worker_environ
from dynin_jax.recipes.stages import write_json


def suite_aliases() -> dict[str, str]:
    """{'spatial': 'libero_spatial', ...}: mjx_libero's short suite names."""
    return dict(tasks.SUITE_ALIASES)


def short_name(suite: str) -> str:
    inv = {v: k for k, v in suite_aliases().items()}
    return inv.get(suite, suite)


def resolve_suites(spec) -> list[str]:
    """'all' (every suite mjx_libero registers now) | 'spatial+object' | a list -> full suite names."""
    if isinstance(spec, str):
        spec = list(tasks.SUITES) if spec == "all" else [s for s in spec.replace(",", "+").split("+") if s]
    aliases = suite_aliases()
    out = []
    for s in spec:
        full = aliases.get(s, s)
        if full not in tasks.SUITES:
            raise ValueError(f"suites: {s!r} is not an mjx_libero suite; available: {list(tasks.SUITES)} "
                             f"(short names {sorted(aliases)})")
        out.append(full)
    return out


def resolve_tasks(suites: list[str], task_spec: str) -> list[tuple[str, int, str, str]]:
    """[(suite, index, task name, instruction)] of the chosen task indices ('' = all) of every suite."""
    out = []
    for suite in suites:
        specs = tasks.suite_tasks(suite)
        idx = [int(i) for i in str(task_spec).split(",") if str(i).strip()] if task_spec else range(len(specs))
        for i in idx:
            if not 0 <= i < len(specs):
                raise ValueError(f"collect.tasks: index {i} is outside {suite}'s {len(specs)} tasks")
            out.append((suite, i, specs[i].name, specs[i].instruction))
    return out


@dataclasses.dataclass(frozen=True)
class TaskJob:
    suite: str
    index: int
    name: str
    root: str
    episodes: int
    heldout: int
    num_envs: int
    image_size: int
    backend: str
    only_success: bool
    impl: str = "jax"            # MJX implementation when backend == 'mjx'
    renderer: str = "auto"       # 'warp' with backend 'c': C physics, MJX-Warp frames (GPU without OpenGL)
    init: str = "random"         # 'random': fresh layouts (demo_seed); 'fixed': stored states 0 .. E - 1

    @property
    def train_path(self) -> str:
        return os.path.join(self.root, "demos", self.suite, f"{self.name}.mcap")

    @property
    def heldout_path(self) -> str:
        return os.path.join(self.root, "heldout", self.suite, f"{self.name}.mcap")


def collect_one(job: TaskJob) -> dict:
    """Simulate one task's `episodes` expert demos; write its train / held-out (the last `heldout`) shards."""

    t0 = time.time()
    first_heldout = job.episodes - job.heldout
    counts = {"attempted": 0, "success": 0, "train": 0, "heldout": 0, "train_steps": []}
    for p in (job.train_path, job.heldout_path):
        if os.path.exists(p):
            os.remove(p)  # a unit that runs again rewrites both shards
    with DemoWriter(os.path.join(job.root, "demos"), job.suite, format="mcap") as train_w, \
            DemoWriter(os.path.join(job.root, "heldout"), job.suite, format="mcap") as held_w:
        for demo in collect.collect_task(f"{job.suite}/{job.name}", job.episodes, num_envs=job.num_envs,
                                 image_size=job.image_size, backend=job.backend, impl=job.impl,
                                 renderer=job.renderer, init=job.init):
            counts["attempted"] += 1
            counts["success"] += bool(demo.success)
            if job.only_success and not demo.success:
                continue
            if demo.index >= first_heldout:
                held_w.add(demo)
                counts["heldout"] += 1
            else:
                train_w.add(demo)
                counts["train"] += 1
                counts["train_steps"].append(int(demo.actions.shape[0]))
    if counts["train"] == 0:
        raise RuntimeError(f"{job.suite}/{job.name}: no successful expert demo among demos "
                           f"0..{first_heldout - 1}; nothing to train on")
    counts["wall_s"] = round(time.time() - t0, 2)
    counts["outputs"] = [p for p in (job.train_path, job.heldout_path) if os.path.exists(p)]
    return counts


def collect_many(jobs: list[TaskJob], workers: int) -> list[dict]:
    """collect_one over jobs: C MuJoCo in `workers` spawned processes when > 1 (JAX does not survive fork);
    MJX in `workers` threads of this process, the accelerator's (at demo batch sizes a task's setup, compilation
    and shard encoding outweigh its steps; threads overlap them)."""
    if workers <= 1 or len(jobs) <= 1:
        return [collect_one(j) for j in jobs]
    if any(j.backend == "mjx" for j in jobs):
        with ThreadPoolExecutor(min(workers, len(jobs)), thread_name_prefix="collect") as pool:
            return list(pool.map(collect_one, jobs))

    # the workers simulate on CPU (C MuJoCo); off the accelerator the parent may hold unless they render on it
    renderer = "warp" if any(j.renderer == "warp" for j in jobs) else "auto"
    if renderer == "warp":
        warm_warp_renderer(f"{jobs[0].suite}/{jobs[0].index}", jobs[0].image_size)
    ctx = mp.get_context("spawn")
    with temporary_environ(worker_environ(renderer)), \
            ctx.Pool(workers, initializer=pin_worker_gpu, initargs=(ctx.Value("i", 0), renderer)) as pool:
        return pool.map(collect_one, jobs, chunksize=1)


def build_source(root: str, source: str, shard_paths: list[str], pipeline: dict) -> list[str]:
    """shards/<source>/ with relative links to the training shards, stats.json, manifest.json; and
    shards/pipeline.json. Returns the files written."""

    src_dir = os.path.join(root, "shards", source)
    os.makedirs(src_dir, exist_ok=True)
    for f in os.listdir(src_dir):
        if f.endswith(".mcap"):
            os.remove(os.path.join(src_dir, f))
    shards = []
    for p in sorted(shard_paths):
        suite = os.path.basename(os.path.dirname(p))
        link = os.path.join(src_dir, f"{suite}__{os.path.basename(p)}")
        os.symlink(os.path.relpath(p, src_dir), link)
        with ShardReader(link) as sh:
            steps = [e.num_steps for e in sh.episodes]
        shards.append({"file": os.path.basename(link), "episodes": len(steps), "episode_steps": steps,
                       "steps": int(sum(steps)), "transitions": int(sum(s - 1 for s in steps))})
    stats = compute_shard_dir_stats(src_dir, source)
    written = [write_stats(src_dir, stats)]
    manifest = {"source": source, "format": "dynin-mcap-v1", "complete": True, "hz": 20.0,
                "cameras": {"primary": "agentview", "wrist": "robot0_eye_in_hand"}, "shards": shards,
                "num_episodes": sum(s["episodes"] for s in shards), "num_steps": sum(s["steps"] for s in shards),
                "num_transitions": sum(s["transitions"] for s in shards)}
    written.append(write_json(os.path.join(src_dir, "manifest.json"), manifest))
    written.append(write_json(os.path.join(root, "shards", "pipeline.json"), {"mixture": {source: 1.0}, **pipeline}))
    return written


def episodes_of(paths: list[str]):
    """Yields (path, episode index, EpisodeEntry) over shards."""
    for p in paths:
        with ShardReader(p) as sh:
            for i, e in enumerate(sh.episodes):
                yield p, i, e


def read_frames(path: str, episode: int, steps, role: str = "primary", size: int | None = None) -> np.ndarray:
    """uint8[len(steps), H, W, 3] frames of one episode (resized to size x size when given)."""
    with ShardReader(path) as sh:
        out = []
        for data, _ in sh.frames(episode, role, [int(s) for s in steps]):
            img = codec.decode_image(data)
            if size is not None and img.shape[:2] != (size, size):
                img = codec.resize(np.ascontiguousarray(img), (size, size))
            out.append(img)
    return np.stack(out)


def frame_pool(paths: list[str], *, stride: int, max_frames: int, size: int, seed: int = 0) -> np.ndarray:
    """uint8[N, size, size, 3]: every `stride`-th primary frame of the shards' episodes, at most max_frames
    (episodes taken in a seeded order so a cap keeps every task represented)."""
    eps = list(episodes_of(paths))
    order = np.random.default_rng(seed).permutation(len(eps))
    per_ep = max(1, -(-max_frames // max(len(eps), 1)))
    frames = []
    total = 0
    for k in order:
        p, i, e = eps[k]
        steps = list(range(0, e.num_steps, max(1, stride)))[:per_ep]
        frames.append(read_frames(p, i, steps, size=size))
        total += len(steps)
        if total >= max_frames:
            break
    if not frames:
        raise ValueError(f"no frames in {len(paths)} shards")
    return np.concatenate(frames)[:max_frames]
