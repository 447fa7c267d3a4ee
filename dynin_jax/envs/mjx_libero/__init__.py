"""Batched LIBERO (Spatial, Object, Goal, Long) in MuJoCo (C backend on CPU, MJX on GPU).

    from dynin_jax.envs import mjx_libero
    env = mjx_libero.make('libero_spatial/0', num_envs=4, backend='c')

Parts (README.md in this folder has the details): scene/ (robot, objects, MJCF assembly, layout sampler),
physics/ (controller, C MuJoCo and MJX backends), tasks/ (the 40 tasks, predicates, initial states, instruction
tracks), perturb/ (LIBERO-Plus), experts/ (scripted skills), render.py, env.py (the API), collect.py (expert demos).
"""

import os as _os

# Offscreen rendering without a display: EGL (GPU, or Mesa's software EGL), else OSMesa. Must precede
# `import mujoco`, which fails outright when MUJOCO_GL names a library that is absent; with neither,
# rendering is disabled (physics still works; the CPU renderer then raises a clear error).
if "MUJOCO_GL" not in _os.environ and not _os.environ.get("DISPLAY"):
    import ctypes.util as _cu
    _os.environ["MUJOCO_GL"] = ("egl" if _cu.find_library("EGL") else
                                "osmesa" if _cu.find_library("OSMesa") else "disable")

from .env import Env, EnvConfig, EnvState, make  # noqa: E402
from .physics.controller import OSCConfig  # noqa: E402
from .scene.assembly import SimConfig  # noqa: E402
from .tasks.spec import SUITE_ALIASES, SUITES  # noqa: E402
from .tasks.suites import TASKS, get_task, suite_tasks  # noqa: E402


def list_tasks(suite: str | None = None) -> list[str]:
    """Full task names ('<suite>/<file name>'), LIBERO order; suite may be an alias ('goal')."""
    suites = SUITES if suite is None else (suite,)
    return [t.full_name for s in suites for t in suite_tasks(s)]


__all__ = ["Env", "EnvConfig", "EnvState", "OSCConfig", "SimConfig", "SUITES", "SUITE_ALIASES", "TASKS", "get_task",
           "list_tasks", "make", "suite_tasks"]
