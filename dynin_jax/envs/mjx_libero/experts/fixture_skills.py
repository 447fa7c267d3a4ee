"""The articulated-fixture and pushing skills, phase machines on arrays like the pick-and-place: drawer pull/push,
knob turn, object push (the plate, in two axis-aligned legs) and door close (the microwave)."""

from __future__ import annotations

import math
from typing import Any

import flax.struct
import numpy as np

from .. import xp as xpl
from ..scene import objects as obj_lib
from ..scene.assembly import SCENES
from .geometry import PAD_BELOW_GRIP, R_DOWN, SAFE_HEIGHT, rz, wrap_half


@flax.struct.dataclass
class SkillState:
    """State of the fixture/push skills: phase, timer, an anchor point and a reference value."""
    phase: Any        # int32[N]
    timer: Any        # int32[N]
    anchor: Any       # float[N, 3]
    ref: Any          # float[N]


def _new_state(xp, ro, eef, ref=None):
    n = ro.xpos.shape[0]
    return SkillState(phase=xp.zeros((n,), xp.int32), timer=xp.zeros((n,), xp.int32), anchor=ro.site_xpos[:, eef],
                      ref=xp.zeros((n,)) if ref is None else ref)


def _r_horizontal(xp, tool_dir):
    """Tool (hand z) along the horizontal unit vectors tool_dir [N, 3], finger axis horizontal, hand x down."""
    z = tool_dir
    y = xp.stack([-z[:, 1], z[:, 0], xp.zeros_like(z[:, 0])], -1)
    x = xpl.cross(xp, y, z)
    return xp.stack([x, y, z], -1)


def _actions(xp, eef, rot, target, r_goal, grip, speed=1.0):
    err = target - eef
    a_pos = xp.clip(err / 0.05, -1.0, 1.0) * speed
    a_rot = xp.clip(xpl.rotation_error(xp, r_goal, rot) / 0.5 * 1.5, -1.0, 1.0)
    g = xp.broadcast_to(xp.asarray(grip, dtype=eef.dtype), eef.shape[:1])
    return xp.concatenate([a_pos, a_rot, g[:, None]], -1).astype(xp.float32), err


def _advance(xp, ph, t, conds):
    """conds: {phase: (condition bool[N], next phase)} -> (phase, timer)."""
    nxt = ph
    for k, (c, to) in conds.items():
        nxt = xp.where((ph == k) & c, to, nxt)
    nxt = nxt.astype(xp.int32)
    return nxt, xp.where(nxt == ph, t + 1, 0).astype(xp.int32)


class _FixtureSkill:
    """Shared start of the fixture/push skills: a fresh SkillState at the current end-effector pose."""
    eef: int

    def reset(self, state) -> SkillState:
        xp = xpl.namespace(state.ro.xpos)
        return _new_state(xp, state.ro, self.eef)


class DrawerSkill(_FixtureSkill):
    """Pull a drawer open (pinch its handle across x, tool pointing into the cabinet) or push it closed.

    Phases: 0 rise/turn to above a stand-off point in front of the handle, 6 down to it, 1 move in, 2 close the fingers (pull) /
    keep them closed (push), 3 pull or push along the slide axis until the joint target, 4 release, 5 back off.
    """

    def __init__(self, env, part: str, close: bool):
        idx = env.index
        fixture = next(f for f, _, _ in env.task.fixtures if part.startswith(f + "_"))
        level = part[len(fixture) + 1:].split("_")[0]
        self.body = idx.body_ids[f"{fixture}_{level}_drawer"]
        self.qadr = idx.joint_qpos[f"{fixture}_{level}_level"]
        self.close = close
        self.eef = idx.eef_site
        self.target = 0.008 if close else -0.17    # beyond the joint range: the limit stops the drawer
        self.handle_y = obj_lib.HANDLE_Y - obj_lib.HANDLE_HALF[1]   # handle's outer face (drawer frame)


    def act(self, state, s):
        ro = state.ro
        xp = xpl.namespace(ro.xpos)
        eef, rot = ro.site_xpos[:, self.eef], ro.site_xmat[:, self.eef]
        r_d = ro.xmat[:, self.body]
        out = -r_d[:, :, 1]                                   # opening direction (world), horizontal
        q = ro.qpos[:, self.qadr]
        face = ro.xpos[:, self.body] + (r_d @ xp.asarray(np.array([0.0, self.handle_y, 0.0]))[:, None])[..., 0]
        # pull: pad tips 1.2 cm into the handle depth; push: tips on the handle's outer face
        grip = face + out * (PAD_BELOW_GRIP - (0.012 if not self.close else -0.004))
        stand = grip + out * 0.09
        ph, t = s.phase, s.timer
        travel = (self.target - q) if self.close else (q - self.target)    # metres left along the slide
        push_tgt = eef - out * xp.clip(travel, 0.0, 0.05)[:, None] * (1.0 if self.close else -1.0)
        target = xp.where((ph == 0)[:, None], stand + xp.asarray([0.0, 0.0, 0.12]), grip)
        target = xp.where((ph == 6)[:, None], stand, target)
        target = xp.where((ph == 3)[:, None], push_tgt, target)
        target = xp.where(((ph == 4) | (ph == 5))[:, None], s.anchor + out * 0.08 + xp.asarray([0.0, 0.0, 0.03]),
                          target)
        # unwind toward the robot (x < 0): far out at full extension the elbow locks straight
        target = xp.where((ph == 7)[:, None], s.anchor + out * 0.08 + xp.asarray([-0.15, 0.0, 0.08]), target)
        r_goal = _r_horizontal(xp, -out)
        r_goal = xp.where((ph == 7)[:, None, None], xp.asarray(R_DOWN), r_goal)    # unwind to pointing down
        closed = (ph == 2) | (ph == 3) if not self.close else ph <= 3
        a, err = _actions(xp, eef, rot, target, r_goal, 0.0, 1.0)
        a = xp.concatenate([a[:, :6], xp.where(closed, 1.0, -1.0)[:, None].astype(a.dtype)], -1)
        dist = xp.sqrt(xp.sum(err ** 2, -1))
        rot_mag = xp.sqrt(xp.sum(xpl.rotation_error(xp, r_goal, rot) ** 2, -1))
        reached = (q > self.target - 0.004) if self.close else (q < -0.155)
        nxt, timer = _advance(xp, ph, t, {
            0: (((dist < 0.03) & (rot_mag < 0.1)) | (t > 80), 6),
            6: (((dist < 0.012) & (rot_mag < 0.06)) | (t > 40), 1),
            1: ((dist < 0.006) | (t > 40), 2),
            2: (t >= (6 if not self.close else 0), 3),
            3: (reached | (t > 80), 4),
            4: (t >= 5, 5),
            5: ((dist < 0.03) | (t > 20), 7)})
        anchor = xp.where(((nxt == 4) & (ph == 3))[:, None], eef, s.anchor)
        done = (ph == 7) & (((dist < 0.05) & (rot_mag < 0.4)) | (t > 12))
        return a, s.replace(phase=nxt, timer=timer, anchor=anchor), done


class KnobSkill(_FixtureSkill):
    """Turn the stove knob on: pinch it from above across its thin side, then yaw the hand by ~1 rad."""

    TURN = 1.0

    def __init__(self, env, fixture: str):
        idx = env.index
        self.body = idx.body_ids[f"{fixture}_knob"]
        self.qadr = idx.joint_qpos[f"{fixture}_button"]
        self.eef = idx.eef_site
        self.top = 2 * obj_lib.KNOB_HALF[2]


    def act(self, state, s):
        ro = state.ro
        xp = xpl.namespace(ro.xpos)
        eef, rot = ro.site_xpos[:, self.eef], ro.site_xmat[:, self.eef]
        knob = ro.xpos[:, self.body]
        q = ro.qpos[:, self.qadr]
        k_yaw = xpl.yaw_of(xp, ro.xmat[:, self.body])
        ph, t = s.phase, s.timer
        grip = knob + xp.asarray([0.0, 0.0, self.top - 0.006])
        hover = grip + xp.asarray([0.0, 0.0, 0.08])
        # finger axis along the knob's x: psi = yaw + pi/2; keep the grasp yaw (ref) while turning
        psi0 = wrap_half(xp, k_yaw + math.pi / 2)
        psi = xp.where(ph >= 2, s.ref, psi0)
        psi = xp.where(ph == 3, s.ref + xp.minimum(q + 0.45, self.TURN + 0.2), psi)
        psi = xp.where(ph >= 4, s.ref + q, psi)
        target = xp.where((ph == 0)[:, None], hover, grip)
        target = xp.where((ph >= 4)[:, None], hover, target)
        r_goal = rz(xp, psi) @ xp.asarray(R_DOWN)
        closed = (ph == 2) | (ph == 3)
        a, err = _actions(xp, eef, rot, target, r_goal, 0.0, xp.where((ph == 1)[:, None], 0.6, 1.0))
        a = xp.concatenate([a[:, :6], xp.where(closed, 1.0, -1.0)[:, None].astype(a.dtype)], -1)
        dist = xp.sqrt(xp.sum(err ** 2, -1))
        rot_mag = xp.sqrt(xp.sum(xpl.rotation_error(xp, r_goal, rot) ** 2, -1))
        nxt, timer = _advance(xp, ph, t, {
            0: (((dist < 0.01) & (rot_mag < 0.05)) | (t > 60), 1),
            1: ((dist < 0.005) | (t > 40), 2),
            2: (t >= 6, 3),
            3: ((q > 0.75) | (t > 60), 4),
            4: (t >= 5, 5)})
        ref = xp.where((nxt == 2) & (ph == 1), psi0, s.ref)
        done = (ph == 5) & ((dist < 0.02) | (t > 30))
        return a, s.replace(phase=nxt, timer=timer, ref=ref), done


class PushSkill(_FixtureSkill):
    """Push a flat box-collision object (the plate) into a table region with the closed fingers.

    Two axis-aligned legs (first along y to the region's y, then along x; SkillState.ref is the leg index,
    0 at reset), each pushing on a face of the
    object's square collision box (a corner push turns and deflects it). Finger axis along world x, so the
    palm's long side lies across the table, clear of what is behind the plate (libero_goal's cabinet).
    Phases per leg: 0 above the pre-push point, 1 down, 2 push, 3 up (then the next leg, or done).
    """

    def __init__(self, env, obj: str, region_site: str):
        idx = env.index
        self.obj = idx.body_ids[obj]
        self.site = idx.site_ids[region_site]
        self.eef = idx.eef_site
        self.half = 0.5 * obj_lib.ASSETS[dict(env.task.objects)[obj]][0].size[0]   # square collision box
        self.z = SCENES[env.task.scene]["surface_z"] + 0.006 + PAD_BELOW_GRIP
        self.safe_z = SCENES[env.task.scene]["surface_z"] + SAFE_HEIGHT
        self.low_z = SCENES[env.task.scene]["surface_z"] + 0.10
        b = self.TILT
        self.z_tilt = SCENES[env.task.scene]["surface_z"] + 0.006 + PAD_BELOW_GRIP * math.cos(b) + 0.0105 * math.sin(b)

    TILT = 0.45     # x leg: finger axis along y, tool tip leaning away from the robot (the far side is at reach)

    def _r_tilt(self, xp, sgn):
        """Tool axis (sin b * -sgn, 0, -cos b): tip beyond the wrist along the push's back side."""
        b = self.TILT
        zx = -sgn * math.sin(b)
        z = xp.stack([zx, 0.0 * zx, xp.full(zx.shape, -math.cos(b))], -1)
        y = xp.stack([0.0 * zx, 1.0 + 0.0 * zx, 0.0 * zx], -1)
        return xp.stack([xpl.cross(xp, y, z), y, z], -1)


    def act(self, state, s):
        ro = state.ro
        xp = xpl.namespace(ro.xpos)
        eef, rot = ro.site_xpos[:, self.eef], ro.site_xmat[:, self.eef]
        obj, goal = ro.xpos[:, self.obj], ro.site_xpos[:, self.site]
        leg = s.ref
        ph, t = s.phase, s.timer
        on_y = leg < 0.5
        d_along = xp.where(on_y, goal[:, 1] - obj[:, 1], goal[:, 0] - obj[:, 0])
        sgn = xp.where(d_along >= 0, 1.0, -1.0)
        ax = xp.stack([xp.where(on_y, 0.0, 1.0), xp.where(on_y, 1.0, 0.0)], -1)      # leg axis
        lat = xp.stack([xp.where(on_y, 1.0, 0.0), xp.where(on_y, 0.0, 1.0)], -1)     # lateral axis
        u = ax * sgn[:, None]
        # lateral: push slightly off the centre line toward the side that brings the object onto the line
        lat_err = xp.sum((obj[:, :2] - goal[:, :2]) * lat, -1) * xp.where(on_y, 0.0, 1.0)
        lat_off = xp.clip(0.5 * lat_err, -0.015, 0.015)[:, None] * lat
        behind = obj[:, :2] - u * (self.half + 0.012) + lat_off
        pre = obj[:, :2] - u * (self.half + xp.where(on_y, 0.014, 0.03))[:, None]
        xy = xp.where((ph <= 1)[:, None], pre, behind + u * xp.clip(xp.abs(d_along), 0.0, 0.04)[:, None])
        xy = xp.where((ph == 3)[:, None], s.anchor[:, :2], xy)
        z = xp.where(ph == 0, xp.where(leg < 0.5, self.safe_z, self.low_z), xp.where(on_y, self.z, self.z_tilt))
        z = xp.where(ph == 3, self.low_z, z)
        target = xp.concatenate([xy, z[:, None]], -1)
        r_y = rz(xp, xp.full(leg.shape, math.pi / 2)) @ xp.asarray(R_DOWN)      # y leg: finger axis along x
        r_goal = xp.where(on_y[:, None, None], r_y, self._r_tilt(xp, sgn))
        a, err = _actions(xp, eef, rot, target, r_goal, 1.0, 1.0)
        dist = xp.sqrt(xp.sum(err ** 2, -1))
        rot_mag = xp.sqrt(xp.sum(xpl.rotation_error(xp, r_goal, rot) ** 2, -1))
        gap = xp.sqrt(xp.sum((goal[:, :2] - obj[:, :2]) ** 2, -1))
        leg_done = xp.where(on_y, xp.abs(d_along) < 0.01, gap < 0.012)
        nxt, timer = _advance(xp, ph, t, {
            0: (((dist < 0.015) & (rot_mag < 0.08)) | (t > 60), 1),
            1: ((dist < 0.008) | (t > 40), 2),
            2: (leg_done | (t > 120), 3),
            3: (((dist < 0.02) | (t > 20)) & on_y, 0)})
        anchor = xp.where(((nxt == 3) & (ph == 2))[:, None], eef, s.anchor)
        new_leg = xp.where((nxt == 0) & (ph == 3), leg + 1.0, leg)
        done = (ph == 3) & ~on_y & ((dist < 0.02) | (t > 20))
        return a, s.replace(phase=nxt, timer=timer, anchor=anchor, ref=new_leg), done


class DoorSkill(_FixtureSkill):
    """Close a hinged door (microwave) by pushing its outer face along the arc, tool down, fingers closed."""

    RADIUS = 0.20

    def __init__(self, env, fixture: str):
        idx = env.index
        self.body = idx.body_ids[f"{fixture}_door"]
        self.root = idx.body_ids[fixture]
        self.qadr = idx.joint_qpos[f"{fixture}_microjoint"]
        self.eef = idx.eef_site


    def act(self, state, s):
        ro = state.ro
        xp = xpl.namespace(ro.xpos)
        eef, rot = ro.site_xpos[:, self.eef], ro.site_xmat[:, self.eef]
        hinge, r_d = ro.xpos[:, self.body], ro.xmat[:, self.body]
        base_z = ro.xpos[:, self.root, 2]
        q = ro.qpos[:, self.qadr]
        ph, t = s.phase, s.timer
        delta = xp.where(ph == 2, xp.minimum(0.3, 0.02 - q), 0.0)       # lead angle while pushing
        rz = rz(xp, delta)
        along = (rz @ r_d[:, :, 0:1])[..., 0]                             # door panel direction (world)
        outn = -(rz @ r_d[:, :, 1:2])[..., 0]                             # outer face normal
        stand = xp.where((ph <= 1)[:, None], 0.05, 0.012)
        pt = hinge + self.RADIUS * along + stand * outn
        z = xp.where(ph == 0, base_z + 0.30, base_z + 0.10)
        z = xp.where(ph >= 3, base_z + 0.30, z)
        target = xp.concatenate([pt[:, :2], z[:, None]], -1)
        target = xp.where((ph >= 3)[:, None], xp.concatenate([eef[:, :2], z[:, None]], -1), target)
        psi = xp.arctan2(along[:, 0], -along[:, 1])                       # finger axis along the panel
        r_goal = rz(xp, wrap_half(xp, psi)) @ xp.asarray(R_DOWN)
        a, err = _actions(xp, eef, rot, target, r_goal, 1.0, 1.0)
        dist = xp.sqrt(xp.sum(err ** 2, -1))
        rot_mag = xp.sqrt(xp.sum(xpl.rotation_error(xp, r_goal, rot) ** 2, -1))
        nxt, timer = _advance(xp, ph, t, {
            0: (((dist < 0.02) & (rot_mag < 0.1)) | (t > 60), 1),
            1: ((dist < 0.01) | (t > 40), 2),
            2: ((q > -0.002) | (t > 120), 3)})
        done = (ph == 3) & ((dist < 0.02) | (t > 30))
        return a, s.replace(phase=nxt, timer=timer), done
