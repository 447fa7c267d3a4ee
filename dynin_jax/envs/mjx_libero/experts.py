"""Scripted experts from privileged state (batched), for all four suites.

An expert is a sequence of skills derived from the task's goal (`plan_skills`): pick-and-place, drawer
pull/push, knob turn, object push, door close. Each skill is a small phase machine written against
arrays (numpy for the C backend, jax.numpy under jit); `Expert` runs one skill per env and advances an
env to the next skill when the current one reports done (LIBERO-Long's two-stage tasks). Pick-and-place:
  HOVER -> DESCEND -> CLOSE -> SLIDE -> LIFT -> CARRY -> LOWER -> RELEASE -> RETREAT.
Bowls are pinched at the rim (one finger inside the wall, one outside); groceries are grasped from
above across their narrow side. Actions are LIBERO OSC deltas: a = clip((target - eef) / 0.05).
A grasp that fails to lift the object sends the machine back to HOVER.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import flax.struct
import numpy as np

from . import objects as obj_lib
from . import xp as xpl

HOVER, DESCEND, CLOSE, SLIDE, LIFT, CARRY, LOWER, RELEASE, RETREAT, INSERT, BACKOUT = range(11)
PHASES = ("hover", "descend", "close", "slide", "lift", "carry", "lower", "release", "retreat", "insert", "backout")
SLIDE_DIST = 0.07           # bowls in an open drawer are pulled out before lifting (the cabinet top overhangs)
MICROWAVE_PLACE = (0.05, 0.03, 0.012)   # microwave frame: mug centre on the cavity floor, 5 cm toward the hinge's
ENTRY_DIST = 0.17                       # far side (clear of a door open only 75 deg), handle 2 cm behind the door
GOAL_BOWL_ASIDE = (-0.17, 0.06)   # libero_goal: free table spot outside the opened top drawer
DRAWER_PANEL_Y = -0.0875    # drawer frame: inner face of the front panel
DRAWER_OBSTACLE_Y = -0.1042  # cabinet frame: front of the closed drawers' handles (top plate edge: -0.11)
_R_DOWN = np.diag([1.0, -1.0, -1.0])        # eef orientation at the reset pose (yaw 0, pointing down)
# Far targets are approached with the tool tilted away from the base (the arm is near full reach there).
TILT_START, TILT_RANGE, TILT_MAX = 0.66, 0.14, 0.45
SAFE_HEIGHT = 0.30          # eef travel height above the table/floor between far-apart points (clears fixtures)
PAD_BELOW_GRIP = 0.0154
PALM_HALF = (0.03, 0.1)
MAX_GRASP_WIDTH = 0.0795     # span between the pads for a yawed top grasp (the opening is 8 cm)
PAD_HALF_WIDTH = 0.0105     # palm footprint half extents (hand x, finger axis)                     # finger pads reach this far past the grip site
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


def _rz(xp, yaw):
    c, s = xp.cos(yaw), xp.sin(yaw)
    z, o = xp.zeros_like(c), xp.ones_like(c)
    return xp.stack([xp.stack([c, -s, z], -1), xp.stack([s, c, z], -1), xp.stack([z, z, o], -1)], -2)


def _wrap(xp, a):
    return xp.arctan2(xp.sin(a), xp.cos(a))


def _wrap_half(xp, a):
    """Wrap to (-pi/2, pi/2]: the gripper is symmetric under a half turn."""
    return _wrap(xp, 2.0 * a) / 2.0


class PickPlace:
    """Pick `obj` and put it on/in `dest` (an object body, a fixture site, a table region or a container site)."""

    def __init__(self, env, obj: str, dest: str | None, kind: str = "On", place_offset=(0.0, 0.0, 0.0),
                 prefer_theta: float | None = None, point=None):
        """dest None: put it down on the table/floor at world `point` (x, y) (used to clear the way)."""
        import mujoco
        task, idx, m = env.task, env.index, env.model
        self.env = env
        asset = obj_lib.ASSETS[dict(task.objects)[obj]][0]
        self.obj_type = dict(task.objects)[obj]
        rim = asset.grasp == "rim"
        d0 = mujoco.MjData(m)
        mujoco.mj_kinematics(m, d0)
        align_body, align_offset, drawer_qadr, entry = -1, 0.0, -1, ()
        if dest is None:
            from .scene import SCENES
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
        from .scene import SCENES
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
            k = xp.argmin(xp.abs(_wrap(xp, world - p.prefer_theta)), axis=1)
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
        grasp = obj + (_rz(xp, obj_yaw) @ es.grasp_local[..., None])[..., 0]
        psi = _wrap_half(xp, obj_yaw + es.psi_local)
        dest = self._dest(xp, ro)
        ph = es.phase
        if p.align_body >= 0:
            want = xpl.yaw_of(xp, ro.xmat[:, p.align_body]) + p.align_offset
            turn = _wrap_half(xp, want - obj_yaw)                 # object turn still needed (mod pi)
            psi = xp.where((ph >= CARRY) & (ph <= RELEASE), _wrap_half(xp, obj_yaw + turn + es.psi_local), psi)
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

        r_goal = self._tilt(xp, target, psi) @ _rz(xp, psi) @ xp.asarray(_R_DOWN)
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



# ---- articulated-fixture and pushing skills ------------------------------------------------------------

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
        r_goal = xp.where((ph == 7)[:, None, None], xp.asarray(_R_DOWN), r_goal)    # unwind to pointing down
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
        psi0 = _wrap_half(xp, k_yaw + math.pi / 2)
        psi = xp.where(ph >= 2, s.ref, psi0)
        psi = xp.where(ph == 3, s.ref + xp.minimum(q + 0.45, self.TURN + 0.2), psi)
        psi = xp.where(ph >= 4, s.ref + q, psi)
        target = xp.where((ph == 0)[:, None], hover, grip)
        target = xp.where((ph >= 4)[:, None], hover, target)
        r_goal = _rz(xp, psi) @ xp.asarray(_R_DOWN)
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
        from .scene import SCENES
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
        r_y = _rz(xp, xp.full(leg.shape, math.pi / 2)) @ xp.asarray(_R_DOWN)      # y leg: finger axis along x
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
        rz = _rz(xp, delta)
        along = (rz @ r_d[:, :, 0:1])[..., 0]                             # door panel direction (world)
        outn = -(rz @ r_d[:, :, 1:2])[..., 0]                             # outer face normal
        stand = xp.where((ph <= 1)[:, None], 0.05, 0.012)
        pt = hinge + self.RADIUS * along + stand * outn
        z = xp.where(ph == 0, base_z + 0.30, base_z + 0.10)
        z = xp.where(ph >= 3, base_z + 0.30, z)
        target = xp.concatenate([pt[:, :2], z[:, None]], -1)
        target = xp.where((ph >= 3)[:, None], xp.concatenate([eef[:, :2], z[:, None]], -1), target)
        psi = xp.arctan2(along[:, 0], -along[:, 1])                       # finger axis along the panel
        r_goal = _rz(xp, _wrap_half(xp, psi)) @ xp.asarray(_R_DOWN)
        a, err = _actions(xp, eef, rot, target, r_goal, 1.0, 1.0)
        dist = xp.sqrt(xp.sum(err ** 2, -1))
        rot_mag = xp.sqrt(xp.sum(xpl.rotation_error(xp, r_goal, rot) ** 2, -1))
        nxt, timer = _advance(xp, ph, t, {
            0: (((dist < 0.02) & (rot_mag < 0.1)) | (t > 60), 1),
            1: ((dist < 0.01) | (t > 40), 2),
            2: ((q > -0.002) | (t > 120), 3)})
        done = (ph == 3) & ((dist < 0.02) | (t > 30))
        return a, s.replace(phase=nxt, timer=timer), done



# ---- the expert: a sequence of skills -------------------------------------------------------------------

@flax.struct.dataclass
class ExpertState:
    stage: Any        # int32[N] index of the active skill
    skills: Any       # tuple of per-skill states

    @property
    def phase(self):
        """Phase of the active skill (int32[N]), for logging."""
        xp = xpl.namespace(self.stage)
        out = xp.zeros_like(self.stage)
        for k, sk in enumerate(self.skills):
            out = xp.where(self.stage == k, sk.phase, out)
        return out


def plan_skills(env) -> list:
    """Skills that achieve the task's goal, in order: Turnon first, Close last, a closed drawer opened
    before something is put in it, two objects one after the other."""
    task = env.task
    init_on = {p.args[0] for p in task.init if p.name == "Turnon"}
    init_open = {p.args[0] for p in task.init if p.name == "Open"}
    order = {"turnon": 0, "open": 1, "on": 2, "in": 2, "close": 3}
    goal = sorted(task.goal, key=lambda p: order.get(p.name.lower(), 2))
    skills, n_on_same = [], {}
    for p in goal:
        kind = p.name.lower()
        if kind == "turnon":
            if p.args[0] not in init_on:
                skills.append(KnobSkill(env, p.args[0]))
        elif kind == "open":
            skills.append(DrawerSkill(env, p.args[0], close=False))
        elif kind == "close":
            if any(p.args[0] == f for f, t, _ in task.fixtures if t == "microwave"):
                skills.append(DoorSkill(env, p.args[0]))
            else:
                skills.append(DrawerSkill(env, p.args[0], close=True))
        elif kind == "in":
            obj, site = p.args
            is_drawer = any(site.startswith(f + "_") and "cabinet" in t for f, t, _ in task.fixtures)
            if is_drawer and site not in init_open:
                if task.suite == "libero_goal":   # the opened top drawer overhangs the bowl: move it aside first
                    skills.append(PickPlace(env, obj, None, point=GOAL_BOWL_ASIDE))
                skills.append(DrawerSkill(env, site, close=False))
            skills.append(PickPlace(env, obj, site, "In"))
        elif kind == "on":
            obj, dest = p.args
            if dest.startswith(task.workspace + "_") and obj_lib.ASSETS[dict(task.objects)[obj]][0].kind == "plate":
                skills.append(PushSkill(env, obj, dest))
                continue
            offset = (0.0, 0.0, 0.0)
            same = [q for q in task.goal if q.name == "On" and q.args[1] == dest]
            if len(same) > 1:           # two objects on one site (both moka pots): side by side
                k = n_on_same.get(dest, 0)
                n_on_same[dest] = k + 1
                offset = (0.0, (-0.045, 0.045)[k], 0.0)
            skills.append(PickPlace(env, obj, dest, "On", place_offset=offset))
        else:
            raise ValueError(f"{task.full_name}: no skill for goal predicate {p}")
    return skills


def _where_tree(mask, a, b):
    import jax
    xp = xpl.namespace(mask)

    def pick(x, y):
        m = mask.reshape(mask.shape + (1,) * (x.ndim - 1))
        return xp.where(m, x, y)
    return jax.tree.map(pick, a, b)


class Expert:
    """expert = Expert(env); es = expert.reset(state); action, es = expert.act(state, es)."""

    def __init__(self, env, skills=None):
        self.env = env
        self.skills = list(skills) if skills is not None else plan_skills(env)
        if not self.skills:
            raise ValueError(f"{env.task.full_name}: nothing to do for goal {env.task.goal}")

    @property
    def plan(self):
        """The first pick-and-place plan (kept for callers of the single-skill expert)."""
        return next(s.plan for s in self.skills if isinstance(s, PickPlace))

    def reset(self, state) -> ExpertState:
        xp = xpl.namespace(state.ro.xpos)
        n = state.ro.xpos.shape[0]
        return ExpertState(stage=xp.zeros((n,), xp.int32), skills=tuple(sk.reset(state) for sk in self.skills))

    def act(self, state, es: ExpertState):
        """-> (actions float32[N, 7], new ExpertState)."""
        xp = xpl.namespace(state.ro.xpos)
        stage = es.stage
        actions, new_states, dones = None, [], []
        for k, sk in enumerate(self.skills):
            a, st, done = sk.act(state, es.skills[k])
            active = stage == k
            actions = a if actions is None else xp.where(active[:, None], a, actions)
            new_states.append(_where_tree(active, st, es.skills[k]))
            dones.append(done & active)
        last = len(self.skills) - 1
        adv = xp.zeros_like(stage, dtype=bool)
        for k in range(last):
            adv = adv | dones[k]
        nxt = xp.where(adv, xp.minimum(stage + 1, last), stage).astype(xp.int32)
        for k in range(1, len(self.skills)):         # a skill starts from the state it is entered in
            entering = (nxt == k) & (stage != k)
            new_states[k] = _where_tree(entering, self.skills[k].reset(state), new_states[k])
        return actions, es.replace(stage=nxt, skills=tuple(new_states))


def rollout(env, state, expert: Expert | None = None, max_steps: int | None = None, record=None):
    """Runs the expert until every env is done; returns (final state, per-step records list).

    record(state, obs, action) -> dict is called before each step (obs from the previous step).
    """
    expert = expert or Expert(env)
    es = expert.reset(state)
    obs = env.observe(state)
    frames = []
    for _ in range(max_steps or env.max_steps):
        action, es = expert.act(state, es)
        if record is not None:
            frames.append(record(state, obs, action))
        state, obs, _, done, _ = env.step(state, action)
        if bool(np.all(np.asarray(done))):
            break
    return state, frames


def evaluate(task_name: str, episodes: int = 50, num_envs: int = 25, backend: str = "c") -> dict:
    """Expert success on init states 0..episodes-1 (LIBERO protocol): {'success', 'episodes', 'mean_steps'}."""
    import jax

    from .env import make
    ok, steps = [], []
    env = None
    for start in range(0, episodes, num_envs):
        ids = np.arange(start, min(start + num_envs, episodes))
        if env is None or env.num_envs != len(ids):
            env = make(task_name, num_envs=len(ids), backend=backend)
            expert = Expert(env)
        state = env.reset(jax.random.split(jax.random.key(0), len(ids)), init_ids=ids)
        state, _ = rollout(env, state, expert)
        ok.append(np.asarray(state.success))
        steps.append(np.asarray(state.t))
    ok, steps = np.concatenate(ok), np.concatenate(steps)
    return {"task": task_name, "episodes": int(len(ok)), "success": int(ok.sum()),
            "mean_steps": float(steps[ok].mean()) if ok.any() else None, "max_steps": int(steps.max())}


def main(argv=None) -> int:
    """python -m dynin_jax.envs.mjx_libero.experts --suite libero_goal [--episodes 50] [--tasks 0,3]: one JSON line
    per task (suite aliases spatial/object/goal/long work)."""
    import argparse
    import json
    import time

    from .collect import select_tasks
    ap = argparse.ArgumentParser(prog="python -m dynin_jax.envs.mjx_libero.experts", description=main.__doc__)
    ap.add_argument("--suite", required=True)
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--num-envs", type=int, default=25)
    ap.add_argument("--backend", default="c", choices=("c", "mjx"))
    ap.add_argument("--tasks", default="", help="comma-separated task indices (default: all 10)")
    args = ap.parse_args(argv)
    try:
        if not 1 <= args.episodes <= 50:
            raise ValueError(f"--episodes must be in 1..50 (50 stored initial states per task), got {args.episodes}")
        if args.num_envs < 1:
            raise ValueError(f"--num-envs must be >= 1, got {args.num_envs}")
        _, tasks = select_tasks(args.suite, args.tasks)
    except ValueError as e:
        ap.error(str(e))
    for task in tasks:
        t0 = time.time()
        try:
            r = evaluate(task.full_name, args.episodes, args.num_envs, args.backend)
        except NotImplementedError as e:     # a task without a scripted expert yet: say so, keep going
            print(json.dumps({"task": task.full_name, "index": task.index, "error": str(e)}), flush=True)
            continue
        r.update(index=task.index, seconds=round(time.time() - t0, 1))
        print(json.dumps(r), flush=True)
    return 0


if __name__ == "__main__":
    import sys
    sys.exit(main())
