"""Regenerate the 50 stored initial states per task of a suite (tasks/assets/init_states/<suite>.npz).

    python -m dynin_jax.envs.mjx_libero.generate_init_states --suite libero_spatial

Each task's layouts are sampled from its seed (`tasks.init_states.task_seed`) in LIBERO's BDDL regions and
settled with the C backend for 10 no-op steps; the file is written atomically (temp file + rename).
"""

from __future__ import annotations

import argparse
import os

import jax
import numpy as np

from .env import make
from .tasks.init_states import BASE_SEED, NUM_STATES, path, task_seed
from .tasks.suites import canonical_suite, suite_tasks


def generate(task, num: int = NUM_STATES, settle_steps: int = 10) -> np.ndarray:
    """Sample `num` layouts from the task's seed, settle them with the C backend; float32 [num, nq]."""
    env = make(task.full_name, num_envs=num, backend="c", init="random", settle_steps=settle_steps)
    state = env.reset(jax.random.split(jax.random.key(task_seed(task)), num))
    return np.asarray(state.ro.qpos, np.float32)


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m dynin_jax.envs.mjx_libero.generate_init_states", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suite", required=True)
    args = ap.parse_args(argv)
    try:
        args.suite = canonical_suite(args.suite)
    except ValueError as e:
        ap.error(f"--suite: {e}")
    os.makedirs(os.path.dirname(path(args.suite)), exist_ok=True)
    out = {"seed": np.int64(BASE_SEED)}
    for t in suite_tasks(args.suite):
        out[f"task{t.index}"] = generate(t)
        print(f"{t.full_name}: {out[f'task{t.index}'].shape}", flush=True)
    tmp = path(args.suite) + ".tmp.npz"
    np.savez_compressed(tmp, **out)
    os.replace(tmp, path(args.suite))


if __name__ == "__main__":
    main()
