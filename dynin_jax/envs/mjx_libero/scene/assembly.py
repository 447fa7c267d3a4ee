"""Scene assembly: task spec -> MJCF string -> MjModel, plus the index maps both backends read.

Solver settings (SimConfig) are chosen for speed under MJX and documented there.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import mujoco
import numpy as np

from . import objects as obj_lib
from . import robot
from ..tasks.spec import TaskSpec

# Scene constants (reference/libero_tasks.md sections 1 and 4).
TABLE_TOP_Z = 0.90
_TABLETOP_CAM = ((0.6586, 0.0, 1.6104), (0.6380, 0.3048, 0.3048, 0.6380))
_FLOOR_QUAT = (0.6182, 0.3432, 0.3432, 0.6182)
# offset: workspace origin (x, y) added to its BDDL region coordinates; table: (centre x, centre y, half x, half y)
SCENES = {
    "tabletop": dict(robot_base=(-0.66, 0.0, 0.912), pedestal=True, surface_z=TABLE_TOP_Z, offset=(0.0, 0.0),
                     table=(0.0, 0.0, 0.5, 0.6), agentview=_TABLETOP_CAM),
    "floor": dict(robot_base=(-0.6, 0.0, 0.0), pedestal=False, surface_z=0.0, offset=(0.0, 0.0), table=None,
                  agentview=((0.8966, 0.0, 0.65), _FLOOR_QUAT)),
    "kitchen": dict(robot_base=(-0.66, 0.0, 0.912), pedestal=True, surface_z=TABLE_TOP_Z, offset=(0.0, 0.0),
                    table=(0.0, 0.0, 0.5, 0.6), agentview=_TABLETOP_CAM),
    "living_room": dict(robot_base=(-0.51, 0.0, 0.42), pedestal=False, surface_z=0.437, offset=(0.0, 0.0),
                        table=(0.0, 0.0, 0.35, 0.8), agentview=((0.6066, 0.0, 0.96), _FLOOR_QUAT)),
    "study": dict(robot_base=(-0.75, 0.0, 0.912), pedestal=True, surface_z=0.867, offset=(-0.2, 0.0),
                  table=(-0.2, 0.0, 0.45, 0.6), agentview=((0.4586, 0.0, 1.6104), _TABLETOP_CAM[1])),
}
CAMERAS = ("agentview", "robot0_eye_in_hand")


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Physics settings.

    LIBERO runs robosuite at 0.002 s x 25 substeps per 20 Hz action (`SimConfig.libero()`). The default is
    0.005 s x 10 substeps (Playground's Panda timestep): 2.5x less physics per action; the OSC (kp 150,
    critically damped) and the finger servos stay stable under implicitfast, and the experts' success is
    measured with it. Solver: Newton with 8 iterations / 8 line-search steps (converges in 2-4 on these
    scenes), pyramidal cones, dense Jacobians (GPU). MJX-JAX contact caps: `max_contact_points` per condim
    group and `max_geom_pairs` per collider group (a bounding-sphere broadphase) keep the constraint arrays
    small under jit; raise them if a GPU run shows missed contacts (the C backend ignores both).
    """
    timestep: float = 0.005
    substeps: int = 10
    iterations: int = 8
    ls_iterations: int = 8
    max_contact_points: int = 48
    max_geom_pairs: int = 24
    cone: str = "pyramidal"
    visual: str = "primitive"   # robot visuals: 'primitive' | 'robosuite' (the meshes of an installed robosuite)
    mesh_root: str = ""         # with 'robosuite': a robosuite package folder (default: the installed one)

    @classmethod
    def libero(cls) -> "SimConfig":
        return cls(timestep=0.002, substeps=25)

    @property
    def control_dt(self) -> float:
        return self.timestep * self.substeps


def _f(v):
    return " ".join(f"{float(x):.6g}" for x in v)


def _quat_yaw(yaw):
    return (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))


def region_world(task: TaskSpec, region_name: str):
    """Centre (x, y), half extents and yaw range of a workspace region, in world coordinates."""
    r = task.regions[region_name]
    ox, oy = SCENES[task.scene]["offset"]
    return (r.centre[0] + ox, r.centre[1] + oy), r.half, r.yaw


def build_xml(task: TaskSpec, sim: SimConfig = SimConfig()) -> str:
    sc = SCENES[task.scene]
    if sim.visual not in ("primitive", "robosuite"):
        raise ValueError(f"SimConfig.visual must be 'primitive' or 'robosuite', got {sim.visual!r}")
    meshes = sim.visual == "robosuite"
    mesh_assets = robot.mesh_assets_xml(robot.robosuite_assets(sim.mesh_root)) if meshes else ""
    arm_xml, act_xml = robot.panda_xml(sc["robot_base"], pedestal=sc["pedestal"], meshes=meshes)
    env = obj_lib.ENV_COLLIDE
    world = ""
    tab = sc["table"]
    if tab is not None:
        top = sc["surface_z"]
        cx, cy, hx, hy = tab
        world += ('<geom name="floor" type="plane" size="3 3 0.1" rgba="0.72 0.72 0.72 1" contype="0" '
                  'conaffinity="0" group="1" material="floor_mat"/>')
        world += (f'<geom name="table_top" type="plane" size="{hx} {hy} 0.02" pos="{cx} {cy} {top}" '
                  f'material="table_mat" {env}/>')
        world += (f'<geom type="box" size="{hx} {hy} 0.025" pos="{cx} {cy} {top - 0.026}" rgba="0.55 0.42 0.3 1" '
                  'contype="0" conaffinity="0" group="1"/>')
        leg = 0.5 * (top - 0.05)
        for sx in (-1, 1):
            for sy in (-1, 1):
                world += (f'<geom type="box" size="0.025 0.025 {leg:.4f}" pos="{cx + sx * (hx - 0.05):.4f} '
                          f'{cy + sy * (hy - 0.05):.4f} {leg:.4f}" rgba="0.4 0.3 0.2 1" contype="0" conaffinity="0" '
                          'group="1"/>')
        world += ('<geom type="box" size="0.02 2 1.5" pos="-1.6 0 1.5" rgba="0.82 0.82 0.8 1" contype="0" '
                  'conaffinity="0" group="1"/>')
    else:
        world += f'<geom name="floor" type="plane" size="3 3 0.1" material="floor_mat" {env}/>'
        world += ('<geom type="box" size="0.02 2 1.5" pos="-1.6 0 1.5" rgba="0.82 0.82 0.8 1" contype="0" '
                  'conaffinity="0" group="1"/>')
    ws = task.workspace
    z_site = sc["surface_z"] - 0.005
    ox, oy = sc["offset"]
    for rname, reg in task.regions.items():
        (cx, cy), (hx, hy) = reg.centre, reg.half
        cx, cy = cx + ox, cy + oy
        world += (f'<site name="{ws}_{rname}" type="box" pos="{cx} {cy} {z_site}" size="{hx} {hy} 0.007" '
                  'rgba="0 0 1 0" group="4"/>')
    for inst, type_name, region_name in task.fixtures:
        reg = task.regions[region_name]
        yaw = 0.5 * (reg.yaw[0] + reg.yaw[1])
        world += obj_lib.asset_body_xml(inst, type_name, (reg.centre[0] + ox, reg.centre[1] + oy, sc["surface_z"]),
                                        yaw)
    # Movable objects are parked in a row far from the workspace; reset writes their real poses into qpos.
    for k, (inst, type_name) in enumerate(task.objects):
        world += obj_lib.asset_body_xml(inst, type_name, (2.0 + 0.3 * k, 2.0, sc["surface_z"] + 0.01), 0.0)
    cam_pos, cam_quat = sc["agentview"]
    world += f'<camera name="agentview" pos="{_f(cam_pos)}" quat="{_f(cam_quat)}" fovy="45"/>'
    world += ('<light pos="1 1 4" dir="-0.25 -0.25 -1" directional="false" diffuse="0.8 0.8 0.8" '
              'specular="0.3 0.3 0.3" castshadow="false"/>'
              '<light pos="-3 -3 4" dir="0.6 0.6 -0.8" directional="false" diffuse="0.8 0.8 0.8" '
              'specular="0.3 0.3 0.3" castshadow="false"/>')
    return f"""<mujoco model="mjx_libero/{task.suite}/{task.index}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{sim.timestep}" integrator="implicitfast" cone="{sim.cone}" solver="Newton"
          iterations="{sim.iterations}" ls_iterations="{sim.ls_iterations}" jacobian="dense">
    <flag eulerdamp="disable"/>
  </option>
  <custom>
    <numeric name="max_contact_points" data="{sim.max_contact_points}"/>
    <numeric name="max_geom_pairs" data="{sim.max_geom_pairs}"/>
  </custom>
  <visual>
    <global offwidth="512" offheight="512"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.35 0.35 0.35" specular="0.05 0.05 0.05"/>
    <quality shadowsize="0"/>
  </visual>
  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.85 0.87 0.9" rgb2="0.55 0.58 0.62" width="64" height="64"/>
    <texture name="floor_tex" type="2d" builtin="checker" rgb1="0.7 0.7 0.7" rgb2="0.64 0.64 0.64" width="64" height="64"/>
    <material name="floor_mat" texture="floor_tex" texrepeat="8 8"/>
    <texture name="table_tex" type="2d" builtin="flat" rgb1="0.62 0.48 0.34" width="8" height="8"/>
    <material name="table_mat" texture="table_tex" rgba="0.62 0.48 0.34 1"/>
    {mesh_assets}
  </asset>
  <worldbody>{arm_xml}{world}</worldbody>
  <actuator>{act_xml}</actuator>
</mujoco>"""


@dataclasses.dataclass(frozen=True)
class SceneIndex:
    """Integer index maps into MjModel/MjData arrays (all numpy, static)."""
    arm_qpos: np.ndarray        # int[7]
    arm_dof: np.ndarray         # int[7]
    finger_qpos: np.ndarray     # int[2]
    eef_site: int
    hand_body: int
    object_names: tuple         # movable instances, task.objects order
    object_body: np.ndarray     # int[O]
    object_qpos: np.ndarray     # int[O] start of the free joint's 7 qpos
    object_dof: np.ndarray      # int[O] start of the free joint's 6 dofs
    joint_qpos: dict            # fixture joint name -> qpos address
    site_ids: dict              # site name -> id
    body_ids: dict              # body name -> id
    entity_names: tuple         # objects then fixtures (contact entities)
    geom_entity: np.ndarray     # int[ngeom]: entity index or -1 (robot/world)
    robot_geoms: np.ndarray     # int[k] geoms of hand + fingers


def index_scene(task: TaskSpec, m: mujoco.MjModel) -> SceneIndex:
    name2id = lambda kind, n: mujoco.mj_name2id(m, kind, n)  # noqa: E731
    jid = [name2id(mujoco.mjtObj.mjOBJ_JOINT, j) for j in robot.ARM_JOINTS]
    fid = [name2id(mujoco.mjtObj.mjOBJ_JOINT, j) for j in robot.FINGER_JOINTS]
    obj_names = tuple(i for i, _ in task.objects)
    obj_body = np.array([name2id(mujoco.mjtObj.mjOBJ_BODY, n) for n in obj_names], dtype=np.int32)
    obj_jnt = [m.body_jntadr[b] for b in obj_body]
    fixtures = tuple(f[0] for f in task.fixtures)
    entity_names = obj_names + fixtures
    # Every body belongs to the entity whose root body is its ancestor (fixtures have child bodies).
    root_entity = {}
    for e, n in enumerate(entity_names):
        root_entity[name2id(mujoco.mjtObj.mjOBJ_BODY, n)] = e
    body_entity = np.full(m.nbody, -1, dtype=np.int32)
    for b in range(m.nbody):
        a = b
        while a != 0 and a not in root_entity:
            a = m.body_parentid[a]
        body_entity[b] = root_entity.get(a, -1)
    hand = name2id(mujoco.mjtObj.mjOBJ_BODY, robot.HAND_BODY)
    robot_bodies = {hand} | {b for b in range(m.nbody) if m.body_parentid[b] == hand}
    joint_qpos = {}
    for j in range(m.njnt):
        nm = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j)
        if nm and any(nm.startswith(f + "_") for f in fixtures):
            joint_qpos[nm] = int(m.jnt_qposadr[j])
    return SceneIndex(
        arm_qpos=np.array([m.jnt_qposadr[j] for j in jid], dtype=np.int32),
        arm_dof=np.array([m.jnt_dofadr[j] for j in jid], dtype=np.int32),
        finger_qpos=np.array([m.jnt_qposadr[j] for j in fid], dtype=np.int32),
        eef_site=name2id(mujoco.mjtObj.mjOBJ_SITE, robot.EEF_SITE),
        hand_body=hand,
        object_names=obj_names, object_body=obj_body,
        object_qpos=np.array([m.jnt_qposadr[j] for j in obj_jnt], dtype=np.int32),
        object_dof=np.array([m.jnt_dofadr[j] for j in obj_jnt], dtype=np.int32),
        joint_qpos=joint_qpos,
        site_ids={mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_SITE, s): s for s in range(m.nsite)},
        body_ids={mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b): b for b in range(m.nbody)},
        entity_names=entity_names,
        geom_entity=body_entity[m.geom_bodyid].astype(np.int32),
        robot_geoms=np.array([g for g in range(m.ngeom) if m.geom_bodyid[g] in robot_bodies
                              and m.geom_contype[g]], dtype=np.int32),
    )


@functools.lru_cache(maxsize=64)
def compile_task(task: TaskSpec, sim: SimConfig = SimConfig()):
    """(MjModel, SceneIndex) for a task; cached per (task, sim)."""
    xml = build_xml(task, sim)
    try:
        m = mujoco.MjModel.from_xml_string(xml)
    except ValueError as e:  # pragma: no cover - a bug in the generated XML
        raise ValueError(f"scene for {task.full_name} failed to compile: {e}") from e
    return m, index_scene(task, m)
