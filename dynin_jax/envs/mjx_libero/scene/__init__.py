"""The simulated scene: the Panda, the objects and fixtures, their assembly into one MJCF per task, and the layout
sampler that places them.

    robot.py     Panda MJCF (robosuite kinematics, limits, inertials; primitive or robosuite-mesh visuals)
    objects.py   objects and fixtures built from boxes (+ visual cylinders), their sites and grasp data
    assembly.py  task -> MJCF -> MjModel, SimConfig (solver settings), SceneIndex (index maps), cameras
    layout.py    initial placements in LIBERO's BDDL regions (jax; also used on host)
"""

from .assembly import (CAMERAS, SCENES, TABLE_TOP_Z, SceneIndex, SimConfig, build_xml, compile_task, index_scene,
                       region_world)

__all__ = ["CAMERAS", "SCENES", "TABLE_TOP_Z", "SceneIndex", "SimConfig", "build_xml", "compile_task", "index_scene",
           "region_world"]
