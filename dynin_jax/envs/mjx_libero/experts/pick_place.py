"""Pick-and-place, the skill of most tasks, as a phase machine on arrays (numpy for the C backend, jax.numpy under
jit):
  HOVER -> DESCEND -> CLOSE -> SLIDE -> LIFT -> CARRY -> LOWER -> RELEASE -> RETREAT   (+ INSERT, BACKOUT for a
  front-loaded container: the microwave).
Bowls are pinched at the rim (one finger inside the wall, one outside); groceries are grasped from
above across their narrow side; mugs by the handle. Actions are LIBERO OSC deltas: a = clip((target - eef) / 0.05).
A grasp that fails to lift the object sends the machine back to HOVER.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import flax.struct
import mujoco
import numpy as np

from .. import xp as xpl
from ..scene import objects as obj_lib
from ..scene.assembly import SCENES
from .geometry import PAD_BELOW_GRIP, R_DOWN, SAFE_HEIGHT, rz, wrap, wrap_half

HOVER, DESCEND, CLOSE, SLIDE, LIFT, CARRY, LOWER, RELEASE, RETREAT, INSERT, BACKOUT = range(11)
PHASES = ("hover", "descend", "close", "slide", "lift", "carry", "lower", "release", "retreat", "insert", "backout")
SLIDE_DIST = 0.07           # bowls in an open drawer are pulled out before lifting (the cabinet top overhangs)
MICROWAVE_PLACE = (0.05, 0.03, 0.012)   # microwave frame: mug centre on the cavity floor, 5 cm toward the hinge's
ENTRY_DIST = 0.17                       # far side (clear of a door open only 75 deg), handle 2 cm behind the door
DRAWER_PANEL_Y = -0.0875    # drawer frame: inner face of the front panel
DRAWER_OBSTACLE_Y = -0.1042  # cabinet frame: front of the closed drawers' handles (top plate edge: -0.11)
# Far targets are approached with the tool tilted away from the base (the arm is near full reach there).
TILT_START, TILT_RANGE, TILT_MAX = 0.66, 0.14, 0.45
PALM_HALF = (0.03, 0.1)      # palm footprint half extents (hand x, finger axis)
MAX_GRASP_WIDTH = 0.0795     # span between the pads for a yawed top grasp (the opening is 8 cm)
PAD_HALF_WIDTH = 0.0105     # half width of a finger pad (what a yawed grasp adds to the span)
PALM_ABOVE_GRIP = 0.039


@flax.struct.dataclass
class PickPlaceState:
    phase: Any        # int32[N]
    timer: Any        # int32[N] steps spent in the phase
    grasp_local: Any  # float[N, 3] grasp point in the object's yaw frame (from its origin)
    psi_local: Any    # float[N] gripper yaw relative to the object's yaw
    lift_ref: Any     # float[N] object z at grasp time (lift check)
    hold_ref: Any     # float[N, 3] eef - object when the lift ended (drop check)
    anchor: Any       # float[N, 3] eef position when the fingers closed


@dataclasses.dataclass(frozen=True)
class ExpertPlan:
    obj_body: int
    anchor_body: int            # destination point = xpos[anchor_body] + xmat[anchor_body] @ anchor_local
    anchor_local: tuple
    obj_height: float
    grip_height: float          # grip site above the object's origin
    place_clear: float          # object bottom above the destination surface at release
    dest_top: float             # destination surface above its origin (body) or site centre
    carry_clear: float          # object bottom above the destination's top while carrying
    dest_height: float          # height of the destination (walls to clear)
    rim: bool
    rim_radius: float
    rim_dirs: tuple             # candidate grasp directions (radians, object frame)
    prefer_theta: float         # preferred world direction of the rim grasp
    size_xy: tuple
    slide: tuple                # world displacement before lifting (zero unless pulling out of a drawer)
    grasp: str = "top"          # 'rim' | 'top' | 'handle'
    handle: tuple = ()          # handle grasp point (object frame)
    align_body: int = -1        # >= 0: turn the object to yaw(align_body) + align_offset (mod pi) before placing
    align_offset: float = 0.0
    drawer_qadr: int = -1       # >= 0: the destination is a drawer; drop point depends on its opening
    entry: tuple = ()           # front-loaded container (microwave): enter along this anchor-frame direction
    obj_radius: float = 0.0


def _tilt_mat(xp, target, base_xy, psi):
    """Rotation tipping the tool (pointing down) toward the target's horizontal direction from the base.

    Only the component about the finger axis is kept, so the pads stay parallel to what they pinch.
    """
    d = target[:, :2] - xp.asarray(base_xy)[None, :]
    r = xp.sqrt(xp.sum(d * d, -1))
    u = d / xp.maximum(r, 1e-6)[:, None]
    angle = TILT_MAX * xp.clip((r - TILT_START) / TILT_RANGE, 0.0, 1.0)
    fx, fy = xp.sin(psi), -xp.cos(psi)                   # hand y axis (finger travel) at yaw psi
    along = fx * u[:, 1] - fy * u[:, 0]                   # finger axis . (u_y, -u_x)
    axis = xp.stack([fx * along, fy * along, xp.zeros_like(r)], -1)
    return xpl.axis_angle_to_mat(xp, axis * angle[:, None])


def _chord(narrow, wide, dpsi):
    """Span a box needs between the finger pads when the grasp axis is yawed by dpsi off its narrow side."""
    a = abs(dpsi)
    if a >= math.atan2(wide, narrow):
        return wide / max(math.sin(a), 1e-9)
    return narrow / math.cos(a) + 2 * PAD_HALF_WIDTH * math.tan(a)


class PickPlace:
    """Pick `obj` and put it on/in `dest` (an object body, a fixture site, a table region or a container site)."""

    def __init__(self, env, obj: str, dest: str | None, kind: str = "On", place_offset=(0.0, 0.0, 0.0),
                 prefer_theta: float | None = None, point=None):
        """dest None: put it down on the table/floor at world `point` (x, y) (used to clear the way)."""
        task, idx, m = env.task, env.index, env.model
        self.env = env
        asset = obj_lib.ASSETS[dict(task.objects)[obj]][0]
        self.obj_type = dict(task.objects)[obj]
        rim = asset.grasp == "rim"
        d0 = mujoco.MjData(m)
        mujoco.mj_kinematics(m, d0)
        align_body, align_offset, drawer_qadr, entry = -1, 0.0, -1, ()
        if dest is None:
            anchor_body, anchor_local = 0, (float(point[0]), float(point[1]), SCENES[task.scene]["surface_z"])
            dest_top, dest_h, place_clear, carry_clear = 0.0, 0.0, 0.008, 0.04
        elif kind == "On" and dest in dict(task.objects):
            dest_asset = obj_lib.ASSETS[dict(task.objects)[dest]][0]
            anchor_body, anchor_local = idx.body_ids[dest], (0.0, 0.0, 0.0)
            dest_top, dest_h, place_clear, carry_clear = dest_asset.height, dest_asset.height, 0.012, 0.08
        else:
            sid = idx.site_ids[dest]
            anchor_body = int(m.site_bodyid[sid])
            anchor_local = tuple(float(v) for v in m.site_pos[sid])
            ext = np.abs(d0.site_xmat[sid].reshape(3, 3) @ m.site_size[sid])     # world half extents
            owner = next((f for f, t, _ in task.fixtures if dest.startswith(f + "_")), None)
            ftype = dict((f, t) for f, t, _ in task.fixtures).get(owner, "")
            if kind == "In":
                # site centre -> container floor: centre - half_z (+ 1 cm of floor), walls up to centre + half_z
                dest_top, dest_h, place_clear, carry_clear = -ext[2] + 0.012, 2 * ext[2], 0.03, 0.04
                if "cabinet" in ftype:   # drawer: drop at its exposed front part, see _dest
                    drawer_qadr = int(m.jnt_qposadr[m.body_jntadr[anchor_body]])
                    out = -d0.xmat[anchor_body].reshape(3, 3)[:, 1]
                    if prefer_theta is None:   # pinch the rim across the opening: the palm's long side runs
                        prefer_theta = float(math.atan2(out[1], out[0])) + math.pi / 2   # along the cabinet front
                if ftype == "microwave":   # lowered in front of the opening, slid in, released on the floor
                    anchor_local, dest_top, dest_h, place_clear = MICROWAVE_PLACE, 0.0, 0.0, 0.006
                    entry = (0.0, -1.0, 0.0)
                if ftype == "desk_caddy":
                    align_body, align_offset = anchor_body, math.pi / 2     # book's long side along the slot
            elif ftype == "wine_rack":  # holder cup (objects.RACK_CUP), 3 cm walls
                anchor_local, dest_top, dest_h, place_clear, carry_clear = obj_lib.RACK_CUP, 0.0, 0.03, 0.01, 0.04
            else:                       # flat top: cook region, cabinet top, table region
                dest_top, dest_h, place_clear, carry_clear = ext[2], ext[2], 0.012, 0.04
        anchor_local = tuple(float(a + b) for a, b in zip(anchor_local, place_offset))
        if rim:
            grip_h = asset.height - 0.02
            outer = asset.rim_radius or 0.0535
            apothem = outer * math.cos(math.pi / 8) - 0.005
            rim_dirs = tuple(2 * math.pi * k / 8 for k in range(8))
        elif asset.grasp == "handle":
            grip_h, apothem, rim_dirs = asset.handle[2], 0.0, ()
        else:
            grip_h = max(PAD_BELOW_GRIP + 0.004, asset.height - 0.03)
            apothem, rim_dirs = 0.0, ()
        prefer, slide = math.pi / 2 if prefer_theta is None else prefer_theta, (0.0, 0.0, 0.0)
        for p in task.init:
            if p.name == "In" and p.args[0] == obj and p.args[1] in idx.site_ids:
                body = m.site_bodyid[idx.site_ids[p.args[1]]]
                if m.body_jntnum[body] == 1:   # a drawer: pinch across it, pull out along its opening
                    axis = d0.xmat[body].reshape(3, 3) @ m.jnt_axis[m.body_jntadr[body]]
                    slide = tuple(float(v) for v in -SLIDE_DIST * axis)
                    prefer = 0.0
        self.plan = ExpertPlan(
            obj_body=int(idx.body_ids[obj]), anchor_body=int(anchor_body), anchor_local=anchor_local,
            obj_height=asset.height, grip_height=grip_h, place_clear=place_clear, dest_top=float(dest_top),
            carry_clear=carry_clear, dest_height=float(dest_h), rim=rim, rim_radius=apothem + 0.0025,
            rim_dirs=rim_dirs, prefer_theta=prefer, size_xy=tuple(asset.size[:2]) if asset.size else (0.0, 0.0),
            slide=slide, grasp=asset.grasp, handle=tuple(asset.handle), align_body=align_body,
            align_offset=align_offset, drawer_qadr=drawer_qadr, obj_radius=asset.radius, entry=entry)
        self.eef = idx.eef_site
        self.neighbours = [(int(idx.body_ids[inst]), obj_lib.ASSETS[t][0].radius, obj_lib.ASSETS[t][0].height)
                           for inst, t in task.objects if inst != obj]
        self.safe_z = SCENES[task.scene]["surface_z"] + (SAFE_HEIGHT if dest is not None else 0.07)
        self.base_xy = np.array(m.body_pos[idx.body_ids["link0"]][:2], dtype=np.float64)

    def _dest(self, xp, ro):
        p = self.plan
        local = xp.zeros((ro.xpos.shape[0], 3)) + xp.asarray(np.array(p.anchor_local))[None, :]
        if p.drawer_qadr >= 0:
            # Drawer frame y: between the front panel's inner face and the obstacle above the opening (the
            # handle of the drawer above / the top's edge, fixed in the cabinet frame), minus the object radius.
            q = ro.qpos[:, p.drawer_qadr]
            near = DRAWER_PANEL_Y + p.obj_radius + 0.002
            far = DRAWER_OBSTACLE_Y - (obj_lib.DRAWER_Y + q) - p.obj_radius
            local = local + xp.stack([0.0 * q, 0.5 * (near + far), 0.0 * q], -1)
        return ro.xpos[:, p.anchor_body] + (ro.xmat[:, p.anchor_body] @ local[..., None])[..., 0]

    def _tilt(self, xp, target, psi):
        return _tilt_mat(xp, target, self.base_xy, psi)

    # ------------------------------------------------------------------------------------------------
    def reset(self, state) -> PickPlaceState:
        ro = state.ro
        xp = xpl.namespace(ro.xpos)
        p = self.plan
        n = ro.xpos.shape[0]
        obj_yaw = xpl.yaw_of(xp, ro.xmat[:, p.obj_body])
        if p.rim:
            dirs = xp.asarray(np.array(p.rim_dirs))
            world = obj_yaw[:, None] + dirs[None, :]
            k = xp.argmin(xp.abs(wrap(xp, world - p.prefer_theta)), axis=1)
            theta_local = dirs[k]
            grasp_local = xp.stack([p.rim_radius * xp.cos(theta_local), p.rim_radius * xp.sin(theta_local),
                                    xp.full((n,), p.grip_height)], -1)
            psi_local = theta_local + math.pi / 2
        elif p.grasp == "handle":      # pinch the handle bar across the object's x axis
            grasp_local = xp.zeros((n, 3)) + xp.asarray(np.array(p.handle))[None, :]
            psi_local = xp.full((n,), math.pi / 2)
        else:
            grasp_local, psi_local = self._top_grasp(xp, ro, obj_yaw)
        return PickPlaceState(phase=xp.zeros((n,), xp.int32), timer=xp.zeros((n,), xp.int32),
                           grasp_local=grasp_local, psi_local=psi_local,
                           lift_ref=ro.xpos[:, p.obj_body, 2], hold_ref=xp.zeros((n, 3)),
                           anchor=ro.site_xpos[:, self.eef])

    def _top_grasp(self, xp, ro, obj_yaw):
        """Grasp across the narrow side; among small yaw offsets and shifts along the long side, keep the one
        whose palm footprint stays farthest from neighbouring objects tall enough to touch the palm."""
        p = self.plan
        n = ro.xpos.shape[0]
        sx, sy = p.size_xy
        base_psi = 0.0 if sx >= sy else math.pi / 2
        long_half = 0.5 * max(sx, sy)
        narrow, wide = min(sx, sy), max(sx, sy)
        # keep what the pads must span (yawed by dpsi) inside the 8 cm opening
        cands = [(dpsi, shift) for shift in (0.0, -0.015, 0.015) for dpsi in (0.0, -0.25, 0.25, -0.45, 0.45)
                 if abs(shift) <= max(long_half - 0.025, 0.0) + 1e-9
                 and _chord(narrow, wide, dpsi) < MAX_GRASP_WIDTH]
        obj = ro.xpos[:, p.obj_body]
        grip_z = obj[:, 2] + p.grip_height
        best_score = None
        best = None
        for dpsi, shift in cands:
            psi = obj_yaw + base_psi + dpsi
            axis_long = obj_yaw + (0.0 if sx >= sy else math.pi / 2)
            cx = obj[:, 0] + shift * xp.cos(axis_long)
            cy = obj[:, 1] + shift * xp.sin(axis_long)
            clear = xp.full((n,), 1.0)
            for b, radius, height in self.neighbours:
                q = ro.xpos[:, b]
                tall = (q[:, 2] + height) > (grip_z + PALM_ABOVE_GRIP - 0.01)
                dx, dy = q[:, 0] - cx, q[:, 1] - cy
                # neighbour centre in the palm frame (palm x = hand x, long side along the finger axis)
                lx = xp.abs(dx * xp.cos(psi) + dy * xp.sin(psi)) - PALM_HALF[0]
                ly = xp.abs(-dx * xp.sin(psi) + dy * xp.cos(psi)) - PALM_HALF[1]
                gap = xp.sqrt(xp.maximum(lx, 0.0) ** 2 + xp.maximum(ly, 0.0) ** 2) - radius
                clear = xp.minimum(clear, xp.where(tall, gap, 1.0))
            score = xp.minimum(clear, 0.02) - 0.01 * abs(dpsi) - 0.1 * abs(shift)
            if best is None:
                best_score, best = score, (xp.zeros((n,)) + shift, xp.zeros((n,)) + base_psi + dpsi)
            else:
                better = score > best_score + 1e-9
                best = (xp.where(better, shift, best[0]), xp.where(better, base_psi + dpsi, best[1]))
                best_score = xp.maximum(score, best_score)
        shift, psi_local = best
        lx, ly = (shift, xp.zeros((n,))) if sx >= sy else (xp.zeros((n,)), shift)
        grasp_local = xp.stack([lx, ly, xp.full((n,), p.grip_height)], -1)
        return grasp_local, psi_local

    def act(self, state, es: PickPlaceState):
        """-> (actions float32[N, 7], new PickPlaceState, done bool[N])."""
        ro = state.ro
        xp = xpl.namespace(ro.xpos)
        p = self.plan
        eef = ro.site_xpos[:, self.eef]
        rot = ro.site_xmat[:, self.eef]
        obj = ro.xpos[:, p.obj_body]
        obj_yaw = xpl.yaw_of(xp, ro.xmat[:, p.obj_body])
        grasp = obj + (rz(xp, obj_yaw) @ es.grasp_local[..., None])[..., 0]
        psi = wrap_half(xp, obj_yaw + es.psi_local)
        dest = self._dest(xp, ro)
        ph = es.phase
        if p.align_body >= 0:
            want = xpl.yaw_of(xp, ro.xmat[:, p.align_body]) + p.align_offset
            turn = wrap_half(xp, want - obj_yaw)                 # object turn still needed (mod pi)
            psi = xp.where((ph >= CARRY) & (ph <= RELEASE), wrap_half(xp, obj_yaw + turn + es.psi_local), psi)
        dest_top = dest[:, 2] + p.dest_top
        hold = eef - obj                                            # grip offset while carrying
        hover_z = grasp[:, 2] + 0.08
        carry_z = xp.maximum(dest[:, 2] + p.dest_height + p.carry_clear, es.lift_ref + 0.06) + hold[:, 2]
        carry_z = xp.maximum(carry_z, self.safe_z)
        place_z = dest_top + p.place_clear + hold[:, 2]

        slide = xp.asarray(np.array(p.slide))
        slide_tgt = es.anchor + slide[None, :]
        has_slide = bool(np.any(np.array(p.slide) != 0))
        carry_xy = dest[:, :2] + hold[:, :2]
        inside_xy = carry_xy
        if p.entry:
            e_w = (ro.xmat[:, p.anchor_body] @ xp.asarray(np.array(p.entry))[:, None])[..., 0]
            carry_xy = carry_xy + ENTRY_DIST * e_w[:, :2]
        tgt_xy = xp.where((ph <= CLOSE)[:, None], grasp[:, :2], eef[:, :2])
        tgt_xy = xp.where((ph == SLIDE)[:, None], slide_tgt[:, :2], tgt_xy)
        tgt_xy = xp.where(((ph == CARRY) | (ph == LOWER))[:, None], carry_xy, tgt_xy)
        far = xp.sqrt(xp.sum((grasp[:, :2] - eef[:, :2]) ** 2, -1)) > 0.04
        tgt_z = xp.where(ph == HOVER, xp.where(far, xp.maximum(hover_z, self.safe_z), hover_z), grasp[:, 2])
        tgt_z = xp.where(ph == SLIDE, slide_tgt[:, 2] + 0.003, tgt_z)
        tgt_z = xp.where((ph == LIFT) | (ph == CARRY) | (ph == RETREAT), carry_z, tgt_z)
        tgt_z = xp.where((ph == LOWER) | (ph == RELEASE), place_z, tgt_z)
        if p.entry:
            tgt_xy = xp.where((ph == INSERT)[:, None], inside_xy, tgt_xy)
            tgt_xy = xp.where((ph == BACKOUT)[:, None], es.anchor[:, :2] + 0.2 * e_w[:, :2], tgt_xy)
            tgt_z = xp.where(ph == INSERT, place_z, tgt_z)
            tgt_z = xp.where(ph == BACKOUT, es.anchor[:, 2] + 0.005, tgt_z)
        target = xp.concatenate([tgt_xy, tgt_z[:, None]], -1)
        err = target - eef
        dist_xy = xp.sqrt(xp.sum(err[:, :2] ** 2, -1))
        dist = xp.sqrt(xp.sum(err ** 2, -1))

        r_goal = self._tilt(xp, target, psi) @ rz(xp, psi) @ xp.asarray(R_DOWN)
        rot_err = xpl.rotation_error(xp, r_goal, rot)
        rot_mag = xp.sqrt(xp.sum(rot_err ** 2, -1))

        near = xp.abs(err[:, 2]) < 0.04
        speed = xp.where(((ph == DESCEND) | (ph == LOWER)) & near, 0.5, 1.0)
        speed = xp.where(ph == SLIDE, 0.6, speed)
        speed = xp.where((ph == LIFT) & (es.timer < 6), 0.6, speed)
        a_pos = xp.clip(err / 0.05, -1.0, 1.0) * speed[:, None]
        a_rot = xp.clip(rot_err / 0.5 * 1.5, -1.0, 1.0)
        closed = ((ph >= CLOSE) & (ph <= LOWER)) | (ph == INSERT)
        a_grip = xp.where(closed, 1.0, -1.0)
        actions = xp.concatenate([a_pos, a_rot, a_grip[:, None]], -1).astype(xp.float32)

        lifted = obj[:, 2] > es.lift_ref + 0.02
        slipped = (xp.sqrt(xp.sum((hold - es.hold_ref) ** 2, -1)) > 0.045) | ~lifted
        t = es.timer
        nxt = xp.where(ph == HOVER, xp.where(((dist < 0.012) & (rot_mag < 0.06)) | (t > 60), DESCEND, HOVER), ph)
        nxt = xp.where(ph == DESCEND, xp.where((dist < 0.006) | (t > 40), CLOSE, DESCEND), nxt)
        nxt = xp.where(ph == CLOSE, xp.where(t >= 6, SLIDE, CLOSE), nxt)
        slide_done = (dist < 0.01) | (t > 20) if has_slide else xp.ones_like(t, dtype=bool)
        nxt = xp.where(ph == SLIDE, xp.where(slide_done, LIFT, SLIDE), nxt)
        lift_done = (xp.abs(err[:, 2]) < 0.015) | (t > 40)
        nxt = xp.where(ph == LIFT, xp.where(lift_done, xp.where(lifted, CARRY, HOVER), LIFT), nxt)
        nxt = xp.where(ph == CARRY, xp.where((dist_xy < 0.008) | (t > 80), LOWER, CARRY), nxt)
        lowered = (xp.abs(err[:, 2]) < 0.006) | (t > 40)
        if p.entry:
            nxt = xp.where(ph == LOWER, xp.where(lowered & (dist_xy < 0.01), INSERT, LOWER), nxt)
            nxt = xp.where(ph == INSERT, xp.where((dist < 0.008) | (t > 40), RELEASE, INSERT), nxt)
            nxt = xp.where(ph == RELEASE, xp.where(t >= 6, BACKOUT, RELEASE), nxt)
            nxt = xp.where(ph == BACKOUT, xp.where((dist < 0.02) | (t > 30), RETREAT, BACKOUT), nxt)
        else:
            nxt = xp.where(ph == LOWER, xp.where(lowered, RELEASE, LOWER), nxt)
            nxt = xp.where(ph == RELEASE, xp.where(t >= 6, RETREAT, RELEASE), nxt)
        nxt = xp.where((ph == CARRY) & slipped, HOVER, nxt).astype(xp.int32)   # dropped: start over
        entering_close = (nxt == CLOSE) & (ph != CLOSE)
        lift_ref = xp.where(entering_close, obj[:, 2], es.lift_ref)
        anchor = xp.where((entering_close | ((nxt == BACKOUT) & (ph == RELEASE)))[:, None], eef, es.anchor)
        hold_ref = xp.where(((nxt == CARRY) & (ph == LIFT))[:, None], hold, es.hold_ref)
        timer = xp.where(nxt == ph, t + 1, 0).astype(xp.int32)
        done = (ph == RETREAT) & (t >= 5)
        return actions, es.replace(phase=nxt, timer=timer, lift_ref=lift_ref, hold_ref=hold_ref, anchor=anchor), done
