"""Franka Panda + Panda gripper as MJCF, following LIBERO's robosuite model.

Kinematics, joint limits, link inertials, joint damping and torque limits are robosuite 1.4's
`robots/panda/robot.xml` + `PandaGripper` (Franka's published kinematics; robosuite's coarse link
inertials). Collision geometry is primitive: the arm links do not collide (as in MJX Panda models);
palm and fingers are boxes. Visual geometry is primitive capsules/boxes (no meshes are shipped), or, with
`visual='robosuite'`, the Panda and Panda-gripper STL meshes of an installed robosuite wheel (visual only:
contype 0, no mass; the primitives then move to the hidden geom group 3, so physics is unchanged).
"""

from __future__ import annotations

import importlib.util
import os

import numpy as np

ARM_JOINTS = tuple(f"joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("finger_joint1", "finger_joint2")
EEF_SITE = "grip_site"
HAND_BODY = "hand"

# LIBERO / robosuite values (reference/libero_tasks.md section 4).
INIT_QPOS = np.array([0.0, -0.161037389, 0.0, -2.44459747, 0.0, 2.22675220, np.pi / 4])
JOINT_RANGE = np.array([[-2.8973, 2.8973], [-1.7628, 1.7628], [-2.8973, 2.8973], [-3.0718, -0.0698],
                        [-2.8973, 2.8973], [-0.0175, 3.7525], [-2.8973, 2.8973]])
JOINT_DAMPING = (0.1, 0.1, 0.1, 0.1, 0.1, 0.01, 0.01)
TORQUE_LIMIT = np.array([80.0, 80.0, 80.0, 80.0, 12.0, 12.0, 12.0])
FINGER_OPEN = 0.04          # per finger, metres
FINGER_KP = 1000.0
FINGER_FORCE = 20.0

# Bit masks (contype = own bit, conaffinity = bits it collides with).
ENV_BIT, OBJ_BIT, ROBOT_BIT = 1, 2, 4

# (body, parent-frame pos, quat w x y z, inertial pos, mass, diag inertia) -- robosuite robot.xml.
_LINKS = (
    ("link1", (0, 0, 0.333), (1, 0, 0, 0), (0, 0, -0.07), 3.0, 0.3),
    ("link2", (0, 0, 0), (0.707107, -0.707107, 0, 0), (0, -0.1, 0), 3.0, 0.3),
    ("link3", (0, -0.316, 0), (0.707107, 0.707107, 0, 0), (0.04, 0, -0.05), 2.0, 0.2),
    ("link4", (0.0825, 0, 0), (0.707107, 0.707107, 0, 0), (-0.04, 0.05, 0), 2.0, 0.2),
    ("link5", (-0.0825, 0.384, 0), (0.707107, -0.707107, 0, 0), (0, 0, -0.15), 2.0, 0.2),
    ("link6", (0, 0, 0), (0.707107, 0.707107, 0, 0), (0.06, 0, 0), 1.5, 0.1),
    ("link7", (0.088, 0, 0), (0.707107, 0.707107, 0, 0), (0, 0, 0.08), 0.5, 0.05),
)
# Visual "bones" per link (local segments), so the arm reads as a Panda in renders.
_BONES = {
    "link0": [((0, 0, 0.0), (0, 0, 0.24), 0.07)],
    "link1": [((0, 0, -0.19), (0, 0, 0.0), 0.065)],
    "link2": [((0, 0, 0), (0, -0.2, 0), 0.06)],
    "link3": [((0, 0, -0.1), (0, 0, 0.0), 0.06), ((0.0825, 0, -0.05), (0.0825, 0, 0.0), 0.055)],
    "link4": [((0, 0, 0), (-0.0825, 0.1, 0), 0.055)],
    "link5": [((0, 0, -0.26), (0, 0, -0.03), 0.055), ((0, 0.06, -0.03), (0, 0.06, -0.1), 0.035)],
    "link6": [((0, 0, -0.03), (0, 0, 0.02), 0.055), ((0, 0, 0), (0.088, 0, 0), 0.045)],
    "link7": [((0, 0, -0.02), (0, 0, 0.08), 0.045)],
}


HIDDEN_GROUP = 3  # not among the rendered geom groups (0-2)
# (body, mesh file relative to robosuite/models/assets, pos, quat w x y z in our body frame, rgba). Our link
# frames are robosuite's; the gripper's right_gripper (-90 deg about z) and hand_vis (+90 deg) rotations cancel,
# and its finger bodies sit 6 mm below ours.
_MESHES = tuple(
    (f"link{i}", f"robots/panda/meshes/link{i}.stl", (0, 0, 0), (1, 0, 0, 0),
     "0.25 0.25 0.27 1" if i == 7 else "0.95 0.95 0.95 1") for i in range(8)) + (
    ("hand", "grippers/meshes/panda_gripper/hand_vis.stl", (0, 0, 0), (1, 0, 0, 0), "0.92 0.92 0.92 1"),
    ("finger_left", "grippers/meshes/panda_gripper/finger_vis.stl", (0, 0, -0.006), (1, 0, 0, 0), "0.5 0.5 0.5 1"),
    ("finger_right", "grippers/meshes/panda_gripper/finger_vis.stl", (0, 0, -0.006), (0, 0, 0, 1),
     "0.5 0.5 0.5 1"),
)


def robosuite_assets(root: str = "") -> str:
    """The `models/assets` folder of robosuite (located, not imported) or of `root`, a robosuite package folder;
    a ValueError naming the extra when it is absent."""
    if not root:
        spec = importlib.util.find_spec("robosuite")
        if spec is None or not spec.submodule_search_locations:
            raise ValueError("visual='robosuite' needs robosuite's meshes: pip install 'dynin-jax[meshes]' "
                             "(robosuite>=1.5), or SimConfig(visual='primitive')")
        root = list(spec.submodule_search_locations)[0]
    assets = os.path.join(root, "models", "assets")
    missing = [f for _, f, *_ in _MESHES if not os.path.isfile(os.path.join(assets, f))]
    if missing:
        raise ValueError(f"robosuite meshes missing under {assets}: {sorted(set(missing))}")
    return assets


def mesh_assets_xml(assets: str) -> str:
    """<asset> entries (one mesh per file) for the meshes `panda_xml(..., meshes=True)` references."""
    files = sorted({f for _, f, *_ in _MESHES})
    return "".join(f'<mesh name="{_mesh_name(f)}" file="{os.path.join(assets, f)}"/>' for f in files)


def _mesh_name(path: str) -> str:
    return "rs_" + os.path.splitext(path)[0].replace("/", "_")


def _mesh_geoms(body: str) -> str:
    return "".join(
        f'<geom type="mesh" mesh="{_mesh_name(f)}" pos="{_fmt(p)}" quat="{_fmt(q)}" contype="0" conaffinity="0" '
        f'group="1" rgba="{rgba}" mass="0"/>' for b, f, p, q, rgba in _MESHES if b == body)


def _fmt(v) -> str:
    return " ".join(f"{float(x):.6g}" for x in v)


def _link_visuals(body: str, rgba: str, meshes: bool = False) -> str:
    if meshes:
        return _mesh_geoms(body)
    return "".join(
        f'<geom type="capsule" fromto="{_fmt(a)} {_fmt(b)}" size="{r}" contype="0" conaffinity="0" '
        f'group="1" rgba="{rgba}" mass="0"/>' for a, b, r in _BONES.get(body, []))


def _hand_xml(meshes: bool = False) -> str:
    """Hand (robosuite `right_hand` + `PandaGripper`): palm box, two sliding finger boxes, eef site, wrist camera."""
    pad_bits = f'contype="{ROBOT_BIT}" conaffinity="{ENV_BIT | OBJ_BIT}"'
    if meshes:  # the collision boxes stay, out of sight
        pad_bits += f' group="{HIDDEN_GROUP}"'
    finger = lambda side, rng, y: (  # noqa: E731
        f'<body name="finger_{side}" pos="0 0 0.0584">'
        f'<inertial pos="0 {y} 0.03" mass="0.1" diaginertia="1e-4 1e-4 1e-4"/>'
        f'<joint name="finger_joint{1 if side == "left" else 2}" type="slide" axis="0 1 0" range="{rng}" '
        f'damping="100" armature="0.01"/>'
        f'<geom name="finger_{side}_pad" type="box" size="0.0105 0.005 0.027" pos="0 {y} 0.027" '
        f'friction="1.5 0.02 0.0002" condim="4" solref="0.01 1" {pad_bits} rgba="0.85 0.85 0.85 1"/>'
        + (_mesh_geoms(f"finger_{side}") if meshes else "") + '</body>')
    return (
        '<body name="hand" pos="0 0 0.107" quat="0.92388 0 0 -0.382683">'
        '<inertial pos="0 0 0.03" mass="0.8" diaginertia="0.05 0.05 0.05"/>'
        f'<geom name="palm" type="box" size="0.03 0.1 0.028" pos="0 0 0.03" {pad_bits} rgba="0.9 0.9 0.9 1"/>'
        + (_mesh_geoms("hand") if meshes else
           '<geom type="cylinder" size="0.04 0.01" pos="0 0 0.0" contype="0" conaffinity="0" group="1" '
           'rgba="0.25 0.25 0.25 1" mass="0"/>') +
        f'<site name="{EEF_SITE}" pos="0 0 0.097" size="0.005" rgba="1 0 0 0"/>'
        '<camera name="robot0_eye_in_hand" pos="0.05 0 0" quat="0 0.707108 0.707108 0" fovy="75"/>'
        + finger("left", "0 0.04", 0.005) + finger("right", "-0.04 0", -0.005) + "</body>")


def panda_xml(base_pos, *, pedestal: bool, meshes: bool = False) -> tuple[str, str]:
    """Returns (worldbody xml, actuator xml) for a Panda whose `link0` sits at `base_pos` (world); meshes=True
    references the robosuite meshes of `mesh_assets_xml` instead of the primitive visuals."""
    rgba = "0.95 0.95 0.95 1"
    xml = f'<body name="link0" pos="{_fmt(base_pos)}">'
    xml += '<inertial pos="0 0 0.05" mass="4" diaginertia="0.4 0.4 0.4"/>' + _link_visuals("link0", rgba, meshes)
    if pedestal:
        xml += ('<geom type="cylinder" size="0.18 0.45" pos="-0.02 0 -0.46" contype="0" conaffinity="0" '
                'group="1" rgba="0.2 0.2 0.2 1" mass="0"/>')
    closing = ""
    for i, (name, pos, quat, ipos, mass, inertia) in enumerate(_LINKS):
        lo, hi = JOINT_RANGE[i]
        xml += (f'<body name="{name}" pos="{_fmt(pos)}" quat="{_fmt(quat)}">'
                f'<inertial pos="{_fmt(ipos)}" mass="{mass}" diaginertia="{inertia} {inertia} {inertia}"/>'
                f'<joint name="{ARM_JOINTS[i]}" axis="0 0 1" range="{lo} {hi}" damping="{JOINT_DAMPING[i]}"/>'
                + _link_visuals(name, rgba, meshes))
        closing += "</body>"
    xml += _hand_xml(meshes) + closing + "</body>"
    act = "".join(f'<motor name="torq_j{i + 1}" joint="{j}" ctrlrange="{-t} {t}"/>'
                  for i, (j, t) in enumerate(zip(ARM_JOINTS, TORQUE_LIMIT)))
    act += (f'<position name="gripper_finger1" joint="finger_joint1" kp="{FINGER_KP}" ctrlrange="0 {FINGER_OPEN}" '
            f'forcerange="{-FINGER_FORCE} {FINGER_FORCE}"/>'
            f'<position name="gripper_finger2" joint="finger_joint2" kp="{FINGER_KP}" ctrlrange="{-FINGER_OPEN} 0" '
            f'forcerange="{-FINGER_FORCE} {FINGER_FORCE}"/>')
    return xml, act
