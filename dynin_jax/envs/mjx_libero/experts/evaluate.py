"""Expert success on a task's stored initial states (LIBERO protocol), and its CLI:

    python -m dynin_jax.envs.mjx_libero.experts --suite libero_goal [--episodes 50] [--tasks 0,3]
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import numpy as np

from ..env import make
from ..tasks.suites import select_tasks
from .expert import Expert, rollout


def evaluate(task_name: str, episodes: int = 50, num_envs: int = 25, backend: str = "c") -> dict:
    """Expert success on init states 0..episodes-1 (LIBERO protocol): {'success', 'episodes', 'mean_steps'}."""
    ok, steps = [], []
    env = None
    for start in range(0, episodes, num_envs):
        ids = np.arange(start, min(start + num_envs, episodes))
        if env is None or env.num_envs != len(ids):
            env = make(task_name, num_envs=len(ids), backend=backend)
            expert = Expert(env)
        state = env.reset(jax.random.split(jax.random.key(0), len(ids)), init_ids=ids)
        state, _ = rollout(env, state, expert)
        ok.append(np.asarray(state.success))
        steps.append(np.asarray(state.t))
    ok, steps = np.concatenate(ok), np.concatenate(steps)
    return {"task": task_name, "episodes": int(len(ok)), "success": int(ok.sum()),
            "mean_steps": float(steps[ok].mean()) if ok.any() else None, "max_steps": int(steps.max())}


def main(argv=None) -> int:
    """python -m dynin_jax.envs.mjx_libero.experts --suite libero_goal [--episodes 50] [--tasks 0,3]: one JSON line
    per task (suite aliases spatial/object/goal/long work)."""
    ap = argparse.ArgumentParser(prog="python -m dynin_jax.envs.mjx_libero.experts", description=main.__doc__)
    ap.add_argument("--suite", required=True)
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--num-envs", type=int, default=25)
    ap.add_argument("--backend", default="c", choices=("c", "mjx"))
    ap.add_argument("--tasks", default="", help="comma-separated task indices (default: all 10)")
    args = ap.parse_args(argv)
    try:
        if not 1 <= args.episodes <= 50:
            raise ValueError(f"--episodes must be in 1..50 (50 stored initial states per task), got {args.episodes}")
        if args.num_envs < 1:
            raise ValueError(f"--num-envs must be >= 1, got {args.num_envs}")
        _, tasks = select_tasks(args.suite, args.tasks)
    except ValueError as e:
        ap.error(str(e))
    for task in tasks:
        t0 = time.time()
        try:
            r = evaluate(task.full_name, args.episodes, args.num_envs, args.backend)
        except NotImplementedError as e:     # a task without a scripted expert yet: say so, keep going
            print(json.dumps({"task": task.full_name, "index": task.index, "error": str(e)}), flush=True)
            continue
        r.update(index=task.index, seconds=round(time.time() - t0, 1))
        print(json.dumps(r), flush=True)
    return 0
