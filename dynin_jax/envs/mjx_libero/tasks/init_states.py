"""50 fixed initial states per task: generated reproducibly from a seed, settled, stored as float32 qpos.

File: assets/init_states/<suite>.npz with `task<k>` -> float32[50, nq] and `seed`. Regenerate with
`python -m dynin_jax.envs.mjx_libero.generate_init_states --suite libero_spatial` (the generator steps the env, so
it lives above it; this module only finds, seeds and loads the states the env starts from).
"""

from __future__ import annotations

import os
import zlib

import numpy as np

NUM_STATES = 50
BASE_SEED = 20240617
_DIR = os.path.join(os.path.dirname(__file__), "assets", "init_states")


def path(suite: str) -> str:
    return os.path.join(_DIR, f"{suite}.npz")


DEMO_BASE_SEED = 1_000_000_000   # demo layouts: seeds in [1e9, 1.1e9), disjoint from every task_seed below
MAX_DEMOS_PER_TASK = 1000


def task_seed(task) -> int:
    """The seed of a task's 50 stored states (keys: split(key(task_seed), 50)); in [20240617, 20340617)."""
    return BASE_SEED + zlib.crc32(task.full_name.encode()) % 100_000


def demo_seed(task, index: int) -> int:
    """The seed of demo `index` of a task under init='random': jax.random.key(demo_seed) samples its layout from
    the same placement regions as the stored states, from a seed no stored state used."""
    if not 0 <= int(index) < MAX_DEMOS_PER_TASK:
        raise ValueError(f"demo index {index} must be in [0, {MAX_DEMOS_PER_TASK})")
    return DEMO_BASE_SEED + (zlib.crc32(task.full_name.encode()) % 100_000) * MAX_DEMOS_PER_TASK + int(index)


def load(task, nq: int) -> np.ndarray:
    p = path(task.suite)
    if not os.path.exists(p):
        raise FileNotFoundError(f"no initial states for {task.suite} at {p}; generate them with "
                                f"`python -m dynin_jax.envs.mjx_libero.generate_init_states --suite {task.suite}`")
    with np.load(p) as f:
        key = f"task{task.index}"
        if key not in f:
            raise ValueError(f"{p} has no {key!r}; regenerate the file")
        q = f[key]
    if q.ndim != 2 or q.shape[1] != nq:
        raise ValueError(f"{p}:{key} has shape {q.shape}, expected [*, {nq}] for the current scene; regenerate")
    return q
