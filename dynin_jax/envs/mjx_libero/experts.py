"""Scripted experts from privileged state: approach, grasp, lift, carry, place, release (batched).

One phase machine per task family, written against arrays (numpy for the C backend, jax under jit):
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

HOVER, DESCEND, CLOSE, SLIDE, LIFT, CARRY, LOWER, RELEASE, RETREAT = range(9)
PHASES = ("hover", "descend", "close", "slide", "lift", "carry", "lower", "release", "retreat")
SLIDE_DIST = 0.07           # bowls in an open drawer are pulled out before lifting (the cabinet top overhangs)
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
class ExpertState:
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
    dest_body: int              # -1 when the destination is a site
    dest_site: int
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


class Expert:
    """expert = Expert(env); es = expert.reset(state); action, es = expert.act(state, es)."""

    def __init__(self, env):
        task, idx, m = env.task, env.index, env.model
        self.env = env
        pred = task.goal[0]
        obj, dest = pred.args
        asset = obj_lib.ASSETS[dict(task.objects)[obj]][0]
        self.obj_type = dict(task.objects)[obj]
        rim = asset.grasp == "rim"
        if pred.name == "On":
            dest_asset = obj_lib.ASSETS[dict(task.objects)[dest]][0]
            dest_body, dest_site = idx.body_ids[dest], -1
            dest_top, dest_h, place_clear, carry_clear = dest_asset.height, dest_asset.height, 0.012, 0.08
        else:  # In(obj, container site)
            sid = idx.site_ids[dest]
            half = m.site_size[sid]
            dest_body, dest_site = -1, sid
            # site centre -> container floor: centre - half_z (+ 1 cm of floor), walls up to centre + half_z
            dest_top, dest_h, place_clear, carry_clear = -half[2] + 0.012, 2 * half[2], 0.03, 0.04
        if rim:
            grip_h = asset.height - 0.02
            apothem = 0.0535 * math.cos(math.pi / 8) - 0.005
            rim_dirs = tuple(2 * math.pi * k / 8 for k in range(8))
        else:
            grip_h = max(PAD_BELOW_GRIP + 0.004, asset.height - 0.03)
            apothem, rim_dirs = 0.0, ()
        prefer, slide = math.pi / 2, (0.0, 0.0, 0.0)
        for p in task.init:
            if p.name == "In" and p.args[0] == obj and p.args[1] in idx.site_ids:
                body = m.site_bodyid[idx.site_ids[p.args[1]]]
                if m.body_jntnum[body] == 1:   # a drawer: pinch across it, pull out along its opening
                    import mujoco
                    d = mujoco.MjData(m)
                    mujoco.mj_kinematics(m, d)
                    axis = d.xmat[body].reshape(3, 3) @ m.jnt_axis[m.body_jntadr[body]]
                    slide = tuple(float(v) for v in -SLIDE_DIST * axis)
                    prefer = 0.0
        self.plan = ExpertPlan(
            obj_body=int(idx.body_ids[obj]), dest_body=int(dest_body), dest_site=int(dest_site),
            obj_height=asset.height, grip_height=grip_h, place_clear=place_clear, dest_top=dest_top,
            carry_clear=carry_clear, dest_height=dest_h, rim=rim, rim_radius=apothem + 0.0025,
            rim_dirs=rim_dirs, prefer_theta=prefer, size_xy=tuple(asset.size[:2]) if asset.size else (0.0, 0.0), slide=slide)
        self.eef = idx.eef_site
        self.neighbours = [(int(idx.body_ids[inst]), obj_lib.ASSETS[t][0].radius, obj_lib.ASSETS[t][0].height)
                           for inst, t in task.objects if inst != obj]
        from .scene import SCENES
        self.safe_z = SCENES[task.scene]["surface_z"] + SAFE_HEIGHT
        self.base_xy = np.array(m.body_pos[idx.body_ids["link0"]][:2], dtype=np.float64)

    def _tilt(self, xp, target, psi):
        return _tilt_mat(xp, target, self.base_xy, psi)

    # ------------------------------------------------------------------------------------------------
    def reset(self, state) -> ExpertState:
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
        else:
            grasp_local, psi_local = self._top_grasp(xp, ro, obj_yaw)
        return ExpertState(phase=xp.zeros((n,), xp.int32), timer=xp.zeros((n,), xp.int32),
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

    def act(self, state, es: ExpertState):
        """-> (actions float32[N, 7], new ExpertState)."""
        ro = state.ro
        xp = xpl.namespace(ro.xpos)
        p = self.plan
        eef = ro.site_xpos[:, self.eef]
        rot = ro.site_xmat[:, self.eef]
        obj = ro.xpos[:, p.obj_body]
        obj_yaw = xpl.yaw_of(xp, ro.xmat[:, p.obj_body])
        grasp = obj + (_rz(xp, obj_yaw) @ es.grasp_local[..., None])[..., 0]
        psi = _wrap_half(xp, obj_yaw + es.psi_local)
        if p.dest_body >= 0:
            dest = ro.xpos[:, p.dest_body]
        else:
            dest = ro.site_xpos[:, p.dest_site]
        dest_top = dest[:, 2] + p.dest_top
        hold = eef - obj                                            # grip offset while carrying
        hover_z = grasp[:, 2] + 0.08
        carry_z = xp.maximum(dest[:, 2] + p.dest_height + p.carry_clear, es.lift_ref + 0.06) + hold[:, 2]
        carry_z = xp.maximum(carry_z, self.safe_z)
        place_z = dest_top + p.place_clear + hold[:, 2]

        ph = es.phase
        slide = xp.asarray(np.array(p.slide))
        slide_tgt = es.anchor + slide[None, :]
        has_slide = bool(np.any(np.array(p.slide) != 0))
        carry_xy = dest[:, :2] + hold[:, :2]
        tgt_xy = xp.where((ph <= CLOSE)[:, None], grasp[:, :2], eef[:, :2])
        tgt_xy = xp.where((ph == SLIDE)[:, None], slide_tgt[:, :2], tgt_xy)
        tgt_xy = xp.where(((ph == CARRY) | (ph == LOWER))[:, None], carry_xy, tgt_xy)
        far = xp.sqrt(xp.sum((grasp[:, :2] - eef[:, :2]) ** 2, -1)) > 0.04
        tgt_z = xp.where(ph == HOVER, xp.where(far, xp.maximum(hover_z, self.safe_z), hover_z), grasp[:, 2])
        tgt_z = xp.where(ph == SLIDE, slide_tgt[:, 2] + 0.003, tgt_z)
        tgt_z = xp.where((ph == LIFT) | (ph == CARRY) | (ph == RETREAT), carry_z, tgt_z)
        tgt_z = xp.where((ph == LOWER) | (ph == RELEASE), place_z, tgt_z)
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
        closed = (ph >= CLOSE) & (ph <= LOWER)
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
        nxt = xp.where(ph == LOWER, xp.where((xp.abs(err[:, 2]) < 0.006) | (t > 40), RELEASE, LOWER), nxt)
        nxt = xp.where(ph == RELEASE, xp.where(t >= 6, RETREAT, RELEASE), nxt)
        nxt = xp.where((ph == CARRY) & slipped, HOVER, nxt).astype(xp.int32)   # dropped: start over
        entering_close = (nxt == CLOSE) & (ph != CLOSE)
        lift_ref = xp.where(entering_close, obj[:, 2], es.lift_ref)
        anchor = xp.where(entering_close[:, None], eef, es.anchor)
        hold_ref = xp.where(((nxt == CARRY) & (ph == LIFT))[:, None], hold, es.hold_ref)
        timer = xp.where(nxt == ph, t + 1, 0).astype(xp.int32)
        return actions, es.replace(phase=nxt, timer=timer, lift_ref=lift_ref, hold_ref=hold_ref, anchor=anchor)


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
    """python -m dynin_jax.envs.mjx_libero.experts --suite libero_spatial [--episodes 50]: one JSON line per task."""
    import argparse
    import json
    import time

    from .tasks import suite_tasks
    ap = argparse.ArgumentParser(description=main.__doc__)
    ap.add_argument("--suite", required=True)
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--num-envs", type=int, default=25)
    ap.add_argument("--backend", default="c", choices=("c", "mjx"))
    args = ap.parse_args(argv)
    for task in suite_tasks(args.suite):
        t0 = time.time()
        r = evaluate(task.full_name, args.episodes, args.num_envs, args.backend)
        r.update(index=task.index, seconds=round(time.time() - t0, 1))
        print(json.dumps(r), flush=True)
    return 0


if __name__ == "__main__":
    import sys
    sys.exit(main())
