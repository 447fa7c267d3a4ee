"""LIBERO's BDDL predicates on the batched Readout (reference/libero_tasks.md section 5).

Each predicate compiles (once, with the scene's index maps) into a function Readout -> bool[N] that runs
on numpy (C backend) or jax arrays (MJX). Rules follow LIBERO's code, quirks included: `On a site` and
`In` rotate the offset with R_site (not R_site^T), `In` widens the lower z bound by 1 cm.
"""

from __future__ import annotations

from typing import Callable

from .. import xp as xpl
from .spec import Pred

ON_XY_TOL = 0.03          # On(a, b) horizontal distance of body origins
ON_SITE_BELOW = 0.005     # On(a, site): h_z - 0.005 < d_z < h_z + 0.10
ON_SITE_ABOVE = 0.10
IN_Z_SLACK = 0.01
OPEN_BELOW = {"cabinet": -0.14, "microwave": -1.3}
CLOSE_ABOVE = {"cabinet": 0.0, "microwave": -0.005}
TURNON_AT = 0.5

_PART_JOINT = {"top_region": "top_level", "middle_region": "middle_level", "bottom_region": "bottom_level"}


class Resolver:
    """Maps BDDL names to body/site/joint/contact-pair indices of one compiled scene."""

    def __init__(self, task, model, index):
        self.task, self.m, self.idx = task, model, index
        self.pairs: list[tuple[int, int]] = []

    def entity(self, name: str) -> int:
        return self.idx.entity_names.index(name)

    def body(self, name: str) -> int:
        if name not in self.idx.body_ids:
            raise ValueError(f"{self.task.full_name}: BDDL name {name!r} is no body of the scene")
        return self.idx.body_ids[name]

    def site(self, name: str) -> int:
        if name not in self.idx.site_ids:
            raise ValueError(f"{self.task.full_name}: BDDL name {name!r} is no site of the scene")
        return self.idx.site_ids[name]

    def site_owner(self, site_name: str):
        for e, n in enumerate(self.idx.entity_names):
            if site_name.startswith(n + "_"):
                return e, n
        return None, None

    def pair(self, a: int, b: int) -> int:
        key = (min(a, b), max(a, b))
        if key not in self.pairs:
            self.pairs.append(key)
        return self.pairs.index(key)

    def fixture_kind(self, instance: str) -> str:
        for inst, type_name, _ in self.task.fixtures:
            if inst == instance:
                return "microwave" if "microwave" in type_name else "cabinet" if "cabinet" in type_name else type_name
        raise ValueError(f"{self.task.full_name}: {instance!r} is no fixture")

    def part_joints(self, name: str) -> list[int]:
        """qpos addresses of the joints of a fixture (or of one drawer region of it)."""
        for inst, _, _ in self.task.fixtures:
            if name == inst:
                return [a for j, a in self.idx.joint_qpos.items() if j.startswith(inst + "_")]
            if name.startswith(inst + "_"):
                part = name[len(inst) + 1:]
                joint = f"{inst}_{_PART_JOINT.get(part, part)}"
                if joint in self.idx.joint_qpos:
                    return [self.idx.joint_qpos[joint]]
        raise ValueError(f"{self.task.full_name}: no joint for {name!r}")


def _is_site(res: Resolver, name: str) -> bool:
    return name in res.idx.site_ids and name not in res.idx.body_ids


def compile_pred(pred: Pred, res: Resolver) -> Callable:
    kind = pred.name.lower()
    if kind == "on":
        a, b = pred.args
        ia = res.body(a)
        if _is_site(res, b):
            sid = res.site(b)
            half = res.m.site_size[sid].copy()
            owner, _ = res.site_owner(b)
            pair = res.pair(res.entity(a), owner) if owner is not None else None
            return lambda ro: _on_site(ro, ia, sid, half, pair)
        ib = res.body(b)
        pair = res.pair(res.entity(a), res.entity(b))
        return lambda ro: _on_body(ro, ia, ib, pair)
    if kind == "in":
        a, b = pred.args
        ia, sid = res.body(a), res.site(b)
        half = res.m.site_size[sid].copy()
        return lambda ro: _in_site(ro, ia, sid, half)
    if kind in ("open", "close"):
        (x,) = pred.args
        joints = res.part_joints(x)
        fixture = next(inst for inst, _, _ in res.task.fixtures if x == inst or x.startswith(inst + "_"))
        fk = res.fixture_kind(fixture)
        if kind == "open":
            thr = OPEN_BELOW[fk]
            return lambda ro: _any(ro.qpos[:, joints] < thr)
        thr = CLOSE_ABOVE[fk]
        return lambda ro: _all(ro.qpos[:, joints] > thr)
    if kind in ("turnon", "turnoff"):
        (x,) = pred.args
        joints = res.part_joints(x)
        if kind == "turnon":
            return lambda ro: _any(ro.qpos[:, joints] >= TURNON_AT)
        return lambda ro: _all(ro.qpos[:, joints] < 0.0)
    raise ValueError(f"unsupported predicate {pred.name!r} (supported: On, In, Open, Close, Turnon, Turnoff)")


def compile_goal(goal, res: Resolver) -> Callable:
    fns = [compile_pred(p, res) for p in goal]

    def check(ro):
        out = fns[0](ro)
        for f in fns[1:]:
            out = out & f(ro)
        return out
    return check


def _any(x):
    return x.any(axis=-1)


def _all(x):
    return x.all(axis=-1)


def _on_body(ro, ia, ib, pair):
    xp = xpl.namespace(ro.xpos)
    pa, pb = ro.xpos[:, ia], ro.xpos[:, ib]
    below = pb[:, 2] <= pa[:, 2]
    near = xp.sqrt(xp.sum((pa[:, :2] - pb[:, :2]) ** 2, axis=-1)) < ON_XY_TOL
    return below & near & ro.touching[:, pair]


def _site_offset(ro, ia, sid):
    r = ro.site_xmat[:, sid]                                  # LIBERO: R_site @ (p - p_site)
    return (r @ (ro.xpos[:, ia] - ro.site_xpos[:, sid])[..., None])[..., 0]


def _on_site(ro, ia, sid, half, pair):
    xp = xpl.namespace(ro.xpos)
    d = _site_offset(ro, ia, sid)
    hx, hy, hz = (float(v) for v in half)
    ok = (d[:, 2] > hz - ON_SITE_BELOW) & (d[:, 2] < hz + ON_SITE_ABOVE)
    ok = ok & (xp.abs(d[:, 0]) < hx) & (xp.abs(d[:, 1]) < hy)
    if pair is not None:
        ok = ok & ro.touching[:, pair]
    return ok


def _in_site(ro, ia, sid, half):
    xp = xpl.namespace(ro.xpos)
    ext = xp.abs((ro.site_xmat[:, sid] @ xp.asarray(half, dtype=ro.site_xmat.dtype)[:, None])[..., 0])  # [N, 3]
    p, c = ro.xpos[:, ia], ro.site_xpos[:, sid]
    lo, hi = c - ext, c + ext
    lo_z = lo[:, 2] - IN_Z_SLACK
    inside = (p[:, 0] > lo[:, 0]) & (p[:, 0] < hi[:, 0]) & (p[:, 1] > lo[:, 1]) & (p[:, 1] < hi[:, 1])
    return inside & (p[:, 2] > lo_z) & (p[:, 2] < hi[:, 2])
