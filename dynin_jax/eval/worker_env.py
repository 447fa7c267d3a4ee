"""Environment of spawned env workers (eval lanes, demo collection): C MuJoCo workers stay off the accelerator
the parent holds; workers that render with MJX-Warp share it, one visible GPU each (round robin).
`temporary_environ` sets variables for spawned children, whose interpreter reads them before importing jax.
"""

from __future__ import annotations

import os
import re

# child processes that simulate on the CPU: keep them off an accelerator the parent may hold
CPU_WORKER_ENV = {"JAX_PLATFORMS": "cpu", "XLA_PYTHON_CLIENT_PREALLOCATE": "false", "CUDA_VISIBLE_DEVICES": ""}
# C MuJoCo workers that render through MJX-Warp (renderer='warp'): they share the parent's accelerator, so
# none of them may grab most of its memory up front
GPU_SHARING_WORKER_ENV = {"XLA_PYTHON_CLIENT_PREALLOCATE": "false"}


def visible_gpus() -> list[str]:
    """GPU ids this process may hand to a child, without initialising CUDA: CUDA_VISIBLE_DEVICES when set,
    else the /dev/nvidiaN device nodes."""
    env = os.environ.get("CUDA_VISIBLE_DEVICES")
    if env is not None:
        return [x.strip() for x in env.split(",") if x.strip() and x.strip() != "-1"]
    try:
        nodes = [n[6:] for n in os.listdir("/dev") if re.fullmatch(r"nvidia\d+", n)]
    except OSError:
        return []
    return sorted(nodes, key=int)


def worker_environ(renderer: str = "auto", index: int | None = None) -> dict:
    """Environment of a spawned C MuJoCo worker: off the accelerator unless it renders with MJX-Warp. A
    rendering worker with an `index` on a machine with several GPUs sees one of them (round robin), so a
    hundred workers do not each open a context on every GPU; it runs Warp without CUDA-graph capture
    (DYNIN_WARP_GRAPH_MODE=none) unless the parent's environment sets a mode."""
    env = dict(GPU_SHARING_WORKER_ENV if renderer == "warp" else CPU_WORKER_ENV)
    if renderer == "warp":
        # a worker builds one renderer per task it serves; Warp's own CUDA-graph capture failed at the
        # second ("unknown capture stream"), so it is off unless chosen
        env["DYNIN_WARP_GRAPH_MODE"] = os.environ.get("DYNIN_WARP_GRAPH_MODE", "none")
    if renderer == "warp" and index is not None:
        gpus = visible_gpus()
        if len(gpus) > 1:
            env["CUDA_VISIBLE_DEVICES"] = gpus[int(index) % len(gpus)]
    return env


def pin_worker_gpu(counter, renderer: str) -> None:
    """multiprocessing.Pool initializer: the n-th pool process takes worker_environ(renderer, n)'s GPU.
    Runs before the worker's first job, i.e. before CUDA is initialised in it. `counter`: a shared
    multiprocessing Value('i')."""
    with counter.get_lock():
        n = counter.value
        counter.value += 1
    os.environ.update(worker_environ(renderer, n))


class temporary_environ:
    """`with temporary_environ({'A': '1'}):` sets variables (e.g. for spawned children, whose
    interpreter reads them before importing jax) and restores the previous values afterwards."""

    def __init__(self, env: dict):
        self.env = dict(env)

    def __enter__(self):
        self.saved = {k: os.environ.get(k) for k in self.env}
        os.environ.update(self.env)
        return self

    def __exit__(self, *exc):
        for k, v in self.saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        return False
