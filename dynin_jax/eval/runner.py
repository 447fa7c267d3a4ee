"""`run_evaluation(EvalConfig) -> summary dict`: batched, overlapped, resumable LIBERO rollouts.

Layout: `num_envs` environments form lanes of `lane_size` (one task at a time per lane; a slot whose
episode ended is refilled with the task's next initial state at the next chunk boundary, lanes.py);
lanes are dealt to `groups` policy batches and to `workers` env workers such that every worker holds
lanes of every group. The main thread queries the policy for group g while the workers step the other
groups' lanes (device compute releases the GIL; process workers run C MuJoCo truly in parallel), so
policy queries and env steps overlap instead of alternating. Built-in agents (expert, random) run
closed-loop inside the workers. A task's result is written (atomically) to `tasks/<key>.json` when its
last episode ends; a rerun reuses those files and reruns only unfinished tasks.
"""

from __future__ import annotations

import collections
import concurrent.futures as cf
import importlib.util
import json
import os
import time
from typing import Any, Callable

import numpy as np
from tqdm.auto import tqdm

import dynin_jax.eval.config as config_lib
import dynin_jax.eval.policies as pol
import dynin_jax.eval.report as report
import dynin_jax.eval.video as video
from dynin_jax.envs import mjx_libero
from dynin_jax.envs.mjx_libero import perturb, tasks
from dynin_jax.envs.mjx_libero.env import warm_warp_renderer
from dynin_jax.envs.mjx_libero.tasks import instructions
from dynin_jax.eval.config import EvalConfig, Unit
from dynin_jax.eval.lanes import RunSpec
from dynin_jax.eval.workers import make_workers
from dynin_jax.io.files import atomic_write


class SetupError(ValueError):
    """Bad flags / inputs found before any rollout (the CLI prints these without a traceback)."""


class DefaultEnvFactory:
    """mjx_libero.make (picklable, for worker processes)."""

    def __call__(self, task_name: str, num_envs: int, **kw):
        return mjx_libero.make(task_name, num_envs=num_envs, **kw)

    def check(self, cfg: EvalConfig, conds) -> None:
        """Rejects before any env is built what an env would only reject when its lane starts."""
        if cfg.impl != "warp" and cfg.renderer != "warp":
            return
        if importlib.util.find_spec("warp") is None:
            raise ValueError("--impl warp / --renderer warp need warp-lang (pip install 'mujoco-mjx[warp]'; CUDA GPU "
                             "for speed)")
        visual = sorted({f for c in conds if c.perturb for f in ("camera", "light", "background")
                         if getattr(perturb.parse_perturb(c.perturb), f)})
        if visual:
            raise ValueError(f"--perturb families {visual} are applied by the CPU renderer only; the MJX-Warp "
                             f"renderer cannot show them (use --backend c with --renderer cpu)")


def _unit_instructions(units) -> dict:
    """{'libero_spatial/0 [track=indirect]': text} of every unit (tasks the env registry does not know are skipped)."""
    out = {}
    for u in units:
        try:
            task = tasks.get_task(u.task_name)
        except (KeyError, ValueError):
            continue
        if u.condition.track is not None:
            text = instructions.get(task, u.condition.track)
        else:
            text = task.instruction
        out[f"{u.task_name} ({u.condition.name})"] = text
    return out


def _load_done(cfg: EvalConfig, units: list[Unit], task_dir: str) -> dict:
    done = {}
    fp = cfg.fingerprint()
    for u in units:
        path = os.path.join(task_dir, u.key + ".json")
        if not os.path.exists(path):
            continue
        if cfg.overwrite:
            os.unlink(path)
            continue
        try:
            with open(path) as f:
                res = json.load(f)
        except (OSError, ValueError):
            continue           # unreadable partial file: the task reruns
        if res.get("fingerprint") != fp:
            diff = sorted(k for k in fp if (res.get("fingerprint") or {}).get(k) != fp[k])
            raise ValueError(f"{path} holds a result of a different evaluation (differs in: {', '.join(diff)}); "
                             f"use another --out, or --overwrite to discard it")
        done[u.key] = res
    return done


class _Progress:
    """One bar per suite (episodes over every condition of that suite); the postfix names the condition
    whose episodes finished last."""

    def __init__(self, cfg: EvalConfig, units: list[Unit], done: dict):
        self.bars = {}
        if not cfg.progress:
            return
        suites = list(dict.fromkeys(u.suite for u in units))
        for pos, suite in enumerate(suites):
            us = [u for u in units if u.suite == suite]
            self.bars[suite] = tqdm(total=cfg.episodes * len(us), initial=cfg.episodes * sum(u.key in done for u in us),
                                    desc=config_lib.short_suite(suite), unit="ep", position=pos, leave=True,
                                    dynamic_ncols=True)

    def update(self, unit: Unit, n: int):
        bar = self.bars.get(unit.suite)
        if bar is not None and n:
            if unit.condition.name != "clean":
                bar.set_postfix_str(unit.condition.name, refresh=False)
            bar.update(n)

    def close(self):
        for b in self.bars.values():
            b.close()


class _LaneView:
    def __init__(self, lid, group, worker, row, size):
        self.id, self.group, self.worker, self.row, self.size = lid, group, worker, row, size
        self.unit: Unit | None = None
        self.images = self.proprio = None
        self.instructions = [""] * size
        self.queries: dict[str, list] = collections.defaultdict(list)


def layout(num_lanes: int, groups: int, workers: int):
    """lane -> (group, worker). Groups round-robin; each lane goes to the worker holding the fewest lanes of its
    group (then the fewest lanes): one group's lanes step in parallel, and a worker that must hold several lanes
    holds lanes of different groups (it steps one while the other's policy query runs)."""
    g = max(1, min(groups, num_lanes))
    w = max(1, min(workers, num_lanes))
    same = [[0] * g for _ in range(w)]
    total = [0] * w
    out = []
    for lane in range(num_lanes):
        grp = lane % g
        k = min(range(w), key=lambda i: (same[i][grp], total[i], i))
        same[k][grp] += 1
        total[k] += 1
        out.append((grp, k))
    return out, g, w


def run_evaluation(cfg: EvalConfig, *, env_factory: Callable | None = None, policy: Any = None,
                   on_unit_done: Callable | None = None) -> dict:
    """Runs (or resumes) an evaluation; returns the summary also written to `cfg.out/results.json`.

    env_factory(task_name, num_envs, **make_kwargs) -> env (default mjx_libero.make); policy: an object
    with `act(images, instructions)`, `horizon` (and optionally `reset`, `last_metrics`, `execution`),
    used instead of loading `cfg.checkpoint` (tests, notebooks). on_unit_done(unit, result) is called
    after each task's JSON is written.
    """
    t_start = time.perf_counter()
    try:  # everything that can reject the flags, before any environment is built
        remote = cfg.policy == "checkpoint"
        if policy is not None and not remote:
            raise ValueError(f"a policy object was given, but cfg.policy={cfg.policy!r} (use 'checkpoint')")
        config_lib.validate(cfg if policy is None else cfg.replace(checkpoint=cfg.checkpoint or "."))
        if cfg.worker_kind == "process" and cfg.backend != "c":
            raise ValueError("--worker-kind process runs C MuJoCo workers; use --backend c (MJX runs in threads)")
        all_units = config_lib.units(cfg)
        conds = config_lib.conditions(cfg)
        env_factory = env_factory or DefaultEnvFactory()
        if hasattr(env_factory, "check"):
            env_factory.check(cfg, conds)
        if cfg.videos:
            video.check_writer()
        if remote and policy is None:
            policy = pol.load_policy(cfg)
        execute_steps, image_size = 1, cfg.image_size or 128
        if remote:
            execute_steps = pol.policy_execute_steps(policy, cfg.execute_steps)
            want = pol.policy_image_size(policy)
            if cfg.image_size is not None and cfg.image_size != want:
                raise ValueError(f"--image-size {cfg.image_size} differs from the checkpoint's data.image_size {want}")
            image_size = want
            pol.check_instructions(policy, _unit_instructions(all_units))

        os.makedirs(cfg.out, exist_ok=True)
        task_dir = os.path.join(cfg.out, "tasks")
        os.makedirs(task_dir, exist_ok=True)
        done = _load_done(cfg, all_units, task_dir)
        pending = [u for u in all_units if u.key not in done]
    except ValueError as e:
        raise SetupError(str(e)) from e
    lsize = config_lib.lane_size(cfg)
    num_lanes = max(1, min(cfg.num_envs // lsize, len(pending) or 1))
    spec = RunSpec(env_factory=env_factory, lane_size=lsize, episodes=cfg.episodes, backend=cfg.backend,
                   impl=cfg.impl, renderer=cfg.renderer, image_size=int(image_size), needs_images=remote,
                   needs_proprio=remote and bool(getattr(policy, "needs_proprio", False)),
                   local_agent=None if remote else cfg.policy,
                   execute_steps=execute_steps, seed=cfg.seed, videos=cfg.videos,
                   video_dir=os.path.join(cfg.out, "videos"), video_fps=cfg.video_fps)
    fp = cfg.fingerprint()
    results = dict(done)
    timing = {"policy_queries": 0, "policy_s": 0.0, "env_wait_s": 0.0}
    progress = _Progress(cfg, all_units, done)

    def finish(unit: Unit, res: dict, queries: dict | None):
        res = dict(res)
        res["queries"] = {k: [float(x) for x in v] for k, v in (queries or {}).items()}
        res["fingerprint"] = fp
        atomic_write(os.path.join(task_dir, unit.key + ".json"), json.dumps(config_lib.as_jsonable(res)) + "\n")
        results[unit.key] = res
        if on_unit_done is not None:
            on_unit_done(unit, res)

    if pending:
        lanes_at, ngroups, nworkers = layout(num_lanes, cfg.groups, cfg.workers)
        per_worker = [[i for i, (_, w) in enumerate(lanes_at) if w == k] for k in range(nworkers)]
        if cfg.worker_kind == "process" and cfg.renderer == "warp" and isinstance(env_factory, DefaultEnvFactory):
            warm_warp_renderer(pending[0].task_name, spec.image_size)
        workers = make_workers(cfg.worker_kind, spec, per_worker)
        try:
            if remote:
                _run_remote(spec, policy, lanes_at, ngroups, workers, pending, finish, progress, execute_steps, timing,
                            cfg.deadline_unix)
            else:
                _run_local(lanes_at, workers, pending, finish, progress, timing, cfg.deadline_unix)
        finally:
            for w in workers:
                w.close()
            progress.close()
    else:
        progress.close()

    missing = [u.key for u in all_units if u.key not in results]
    if missing:  # stopped at cfg.deadline_unix: the finished tasks are stored; a rerun resumes
        return {"incomplete": True, "tasks_done": len(all_units) - len(missing), "tasks_total": len(all_units),
                "wall_s": time.perf_counter() - t_start, "out": cfg.out}
    ordered = {u.key: results[u.key] for u in all_units}
    summary = report.summarize(cfg.to_dict(), conds, ordered, time.perf_counter() - t_start,
                               extra={"execute_steps": execute_steps, "lane_size": lsize,
                                      "resumed_tasks": len(done), "timing": timing})
    report.write_all(cfg.out, summary)
    return summary


def _past(deadline_unix: float) -> bool:
    return deadline_unix > 0 and time.time() >= deadline_unix


def _run_local(lanes_at, workers, pending, finish, progress, timing, deadline_unix=0.0):
    queue = collections.deque(pending)
    futures: dict[cf.Future, tuple[int, Unit]] = {}

    def submit(lane):
        if queue and not _past(deadline_unix):
            u = queue.popleft()
            futures[workers[lanes_at[lane][1]].submit("run_unit", lane, u)] = (lane, u)

    for lane in range(len(lanes_at)):
        submit(lane)
    while futures:
        t0 = time.perf_counter()
        ready, _ = cf.wait(list(futures), return_when=cf.FIRST_COMPLETED)
        timing["env_wait_s"] += time.perf_counter() - t0
        for f in ready:
            lane, u = futures.pop(f)
            res = f.result()
            finish(u, res, None)
            progress.update(u, len(res["episodes"]))
            submit(lane)


def _run_remote(spec, policy, lanes_at, ngroups, workers, pending, finish, progress, execute_steps, timing,
                deadline_unix=0.0):
    queue = collections.deque(pending)
    lanes: list[_LaneView] = []
    rows = [0] * ngroups
    for lid, (g, w) in enumerate(lanes_at):
        lanes.append(_LaneView(lid, g, w, rows[g], spec.lane_size))
        rows[g] += spec.lane_size
    if hasattr(policy, "warmup"):
        # compile every batch shape first, so query_ms measures decoding and not XLA
        t0 = time.perf_counter()
        for n in sorted(set(rows)):
            policy.warmup(n)
        timing["warmup_s"] = time.perf_counter() - t0
    driver = pol.PolicyDriver(policy, ngroups, execute_steps)
    futures: dict[int, cf.Future] = {}
    size = spec.image_size

    def assign(lane: _LaneView):
        lane.unit, lane.images, lane.proprio = None, None, None
        lane.queries = collections.defaultdict(list)
        if queue and not _past(deadline_unix):
            lane.unit = queue.popleft()
            futures[lane.id] = workers[lane.worker].submit("start_unit", lane.id, lane.unit)

    def handle(lane: _LaneView, msg: dict):
        if msg["episodes_finished"]:
            progress.update(lane.unit, msg["episodes_finished"])
        if msg["unit_result"] is not None:
            finish(lane.unit, msg["unit_result"], lane.queries)
            assign(lane)
            return
        lane.images, lane.proprio, lane.instructions = msg["images"], msg.get("proprio"), list(msg["instructions"])
        if len(msg["reset_slots"]):        # episodes that started in these slots: forget their per-env state
            driver.reset(lane.group, lane.row + np.asarray(msg["reset_slots"], np.int64))

    for lane in lanes:
        assign(lane)
    while any(lane.unit is not None for lane in lanes):
        for g in range(ngroups):
            glanes = [lane for lane in lanes if lane.group == g]
            while True:
                waiting = [lane for lane in glanes if lane.id in futures]
                if not waiting:
                    break
                for lane in waiting:
                    t0 = time.perf_counter()
                    msg = futures.pop(lane.id).result()
                    timing["env_wait_s"] += time.perf_counter() - t0
                    handle(lane, msg)
            active = [lane for lane in glanes if lane.unit is not None]
            if not active:
                continue
            images = np.concatenate([lane.images if lane.unit is not None else
                                     np.zeros((lane.size, size, size, 3), np.uint8) for lane in glanes])
            # idle lanes' rows are decoded and discarded; they borrow a live instruction because real policies
            # reject empty text (the batch keeps its compiled shape)
            pad = active[0].instructions[0]
            instr = [x for lane in glanes for x in (lane.instructions if lane.unit is not None else [pad] * lane.size)]
            proprio = None
            if spec.needs_proprio:
                width = next(lane.proprio.shape[1] for lane in active)
                proprio = np.concatenate([lane.proprio if lane.unit is not None else
                                          np.zeros((lane.size, width), np.float32) for lane in glanes])
            chunk, metrics = driver.act(g, images, instr, proprio)
            timing["policy_queries"], timing["policy_s"] = driver.calls, driver.seconds
            for lane in active:
                for k, v in metrics.items():
                    if isinstance(v, (int, float)):
                        lane.queries[k].append(float(v))
                futures[lane.id] = workers[lane.worker].submit(
                    "execute", lane.id, chunk[lane.row: lane.row + lane.size])
