"""Initial placements in LIBERO's regions: key -> qpos (jax; also used on host for the C backend).

Objects are placed in the BDDL init order: uniform in their region (LIBERO's 2-5 cm boxes) at the
region's yaw range, on top of a support object (+-1 cm), on a fixture site, or inside a drawer at the
sampled drawer opening. z is the support height (LIBERO's stored z are pre-settling; we settle instead).
The arm starts at robosuite's init_qpos with N(0, 0.02) joint noise, fingers open.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from . import objects as obj_lib
from . import robot
from .assembly import SCENES

ARM_NOISE_STD = 0.02
SUPPORT_XY_NOISE = 0.01
DROP_GAP = 0.001


def _static_site(m, idx, name):
    """World pose of a fixture site with all fixture joints at 0, and the world axis of its slide joint."""
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    sid = idx.site_ids[name]
    body = m.site_bodyid[sid]
    axis = np.zeros(3)
    if m.body_jntnum[body] == 1 and m.jnt_type[m.body_jntadr[body]] == mujoco.mjtJoint.mjJNT_SLIDE:
        j = m.body_jntadr[body]
        axis = d.xmat[body].reshape(3, 3) @ m.jnt_axis[j]
        return d.site_xpos[sid].copy(), axis, int(m.jnt_qposadr[j])
    return d.site_xpos[sid].copy(), axis, -1


def make_sampler(task, m: mujoco.MjModel, idx):
    """Returns sample(key) -> float32 qpos [nq] (pure jax; vmap over keys for a batch)."""
    sc = SCENES[task.scene]
    surface = sc["surface_z"]
    ws = task.workspace
    obj_pos = {n: k for k, n in enumerate(idx.object_names)}
    heights = {inst: obj_lib.ASSETS[t][0].height for inst, t in task.objects}
    joint_ranges = {j: r for j, r in task.init_joints}
    plan = []
    off = np.array(sc["offset"])
    for p in task.init:
        if len(p.args) != 2:
            continue  # (Open x) / (Turnon x): fixture joints, sampled from task.init_joints
        a, b = p.args
        if a not in obj_pos:
            continue  # fixtures are placed by the scene
        k = obj_pos[a]
        if b.startswith(ws + "_") and b[len(ws) + 1:] in task.regions:
            reg = task.regions[b[len(ws) + 1:]]
            plan.append(("region", k, np.array(reg.centre) + off, np.array(reg.half), reg.yaw, surface))
        elif b in obj_pos:
            plan.append(("object", k, obj_pos[b], heights[b]))
        elif b in idx.site_ids:
            pos, axis, qadr = _static_site(m, idx, b)
            if p.name == "In":
                # Drawer region: its site sits at the drawer origin; the drawer bottom is 2.6 cm below.
                jname = next((j for j in joint_ranges if idx.joint_qpos.get(j) == qadr), None)
                plan.append(("drawer", k, pos, axis, qadr, joint_ranges.get(jname, (0.0, 0.0)), -0.026))
            else:
                half = m.site_size[idx.site_ids[b]]
                plan.append(("site", k, pos, np.minimum(half[:2], SUPPORT_XY_NOISE)))
        else:
            raise ValueError(f"{task.full_name}: cannot place {a!r} on/in {b!r}")
    qpos0 = np.array(m.qpos0, dtype=np.float32)
    qpos0[idx.arm_qpos] = robot.INIT_QPOS
    qpos0[idx.finger_qpos] = (robot.FINGER_OPEN, -robot.FINGER_OPEN)
    fixture_joints = [(idx.joint_qpos[j], r) for j, r in task.init_joints]

    def sample(key):
        keys = jax.random.split(key, 2 + len(plan) + len(fixture_joints))
        q = jnp.asarray(qpos0)
        arm = robot.INIT_QPOS + ARM_NOISE_STD * jax.random.normal(keys[0], (7,))
        q = q.at[idx.arm_qpos].set(arm.astype(jnp.float32))
        joint_val = {}
        for i, (qadr, (lo, hi)) in enumerate(fixture_joints):
            v = jax.random.uniform(keys[2 + len(plan) + i], (), minval=lo, maxval=hi)
            joint_val[qadr] = v
            q = q.at[qadr].set(v)
        placed = {}
        for i, step in enumerate(plan):
            kx, ky = jax.random.split(keys[2 + i])
            kind, k = step[0], step[1]
            yaw = jnp.float32(0.0)
            if kind == "region":
                _, _, c, h, yaw_rng, z = step
                xy = jnp.asarray(c) + jax.random.uniform(kx, (2,), minval=-1.0, maxval=1.0) * jnp.asarray(h)
                yaw = jax.random.uniform(ky, (), minval=yaw_rng[0], maxval=yaw_rng[1])
                xyz = jnp.concatenate([xy, jnp.array([z])])
            elif kind == "object":
                _, _, support, h = step
                base = placed[support]
                xy = base[:2] + jax.random.uniform(kx, (2,), minval=-1.0, maxval=1.0) * SUPPORT_XY_NOISE
                xyz = jnp.concatenate([xy, base[2:3] + h])
            elif kind == "site":
                _, _, pos, h = step
                xy = jnp.asarray(pos[:2]) + jax.random.uniform(kx, (2,), minval=-1.0, maxval=1.0) * jnp.asarray(h)
                xyz = jnp.concatenate([xy, jnp.array([pos[2]])])
            else:  # drawer
                _, _, pos, axis, qadr, _, dz = step
                opening = joint_val.get(qadr, 0.0)
                xyz = jnp.asarray(pos) + opening * jnp.asarray(axis) + jnp.array([0.0, 0.0, dz])
            xyz = xyz + jnp.array([0.0, 0.0, DROP_GAP])
            placed[k] = xyz
            quat = jnp.stack([jnp.cos(yaw / 2), 0.0 * yaw, 0.0 * yaw, jnp.sin(yaw / 2)])
            a = int(idx.object_qpos[k])
            q = q.at[a:a + 3].set(xyz.astype(jnp.float32)).at[a + 3:a + 7].set(quat.astype(jnp.float32))
        return q

    return sample
