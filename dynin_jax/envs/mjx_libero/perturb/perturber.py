"""Per-env perturbation draws and their application: `Perturber` draws each env's parameters from its reset keys,
edits the initial qpos (robot, layout), gives the model overrides to render env i with (camera, light, background),
adds the agentview noise and picks the instruction variant."""

from __future__ import annotations

import math

import jax
import mujoco
import numpy as np

from ..scene import objects as obj_lib
from ..scene import robot
from .image_noise import NOISE_KINDS, apply_noise
from .language import language_variants
from .rotations import axis_angle_to_mat, camera_pose, rot_z
from .spec import (BACKGROUND_TINT, CAMERA_AZIMUTH_DEG, CAMERA_DISTANCE_SCALE, CAMERA_ELEVATION_DEG, CAMERA_LOCAL_DEG,
                   FAMILIES, LAYOUT_CANDIDATES, LAYOUT_SHIFT_M, LIGHT_AZIMUTH_DEG, LIGHT_HUES, LIGHT_INTENSITY_STEP,
                   LIGHT_TILT_DEG, LIGHT_TINT, ROBOT_RADIUS_RAD, Perturbation)
from .textures import PLAIN_MATERIAL, TABLE_TEXTURES, WALL_TEXTURES, background_geoms, geom_colour, material_id

_TAG = 0x5E7B_0000          # folded into the reset keys so perturbation draws are independent of init draws


def env_seeds(keys) -> np.ndarray:
    """uint32 [N, 2] per-env seeds from reset keys (typed or raw), independent of the keys' other uses."""
    folded = jax.vmap(lambda k: jax.random.fold_in(k, _TAG))(keys)
    if jax.dtypes.issubdtype(folded.dtype, jax.dtypes.prng_key):
        folded = jax.random.key_data(folded)
    return np.asarray(folded, np.uint32).reshape(folded.shape[0], -1)


def _rng(seed_row, family: str, *extra):
    return np.random.default_rng([int(s) for s in seed_row] + [FAMILIES.index(family)] + [int(e) for e in extra])


class Perturber:
    """Applies a Perturbation to one env: draws per-env parameters at reset, edits initial qpos, gives the model
    overrides to use while rendering env i, adds image noise and rewrites the instruction."""

    def __init__(self, p: Perturbation, task, model, index):
        self.p, self.task, self.m, self.idx = p, task, model, index
        self.cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "agentview")
        if (p.camera or p.noise) and self.cam_id < 0:
            raise ValueError("camera/noise perturbations need the scene's 'agentview' camera")
        self.cam_pos0 = np.array(model.cam_pos[self.cam_id]) if self.cam_id >= 0 else None
        self.cam_quat0 = np.array(model.cam_quat[self.cam_id]) if self.cam_id >= 0 else None
        self.languages = language_variants(task, p.language)
        if p.background:
            self.table_geom, self.wall_geoms = background_geoms(model)
            self.table_mats = [material_id(model, "pert_table_" + t[0]) for t in TABLE_TEXTURES]
            self.wall_mats = [material_id(model, "pert_wall_" + t[0]) for t in WALL_TEXTURES]
            self.plain_mat = material_id(model, PLAIN_MATERIAL)
        if p.layout:
            self._layout_plan()

    # -- reset-time draws ---------------------------------------------------------------------------
    def draw(self, keys) -> dict:
        """Per-env parameters, numpy arrays with leading dim N (stored in EnvState.pert)."""
        seeds = env_seeds(keys)
        n = seeds.shape[0]
        p = self.p
        out = {"seed": seeds}
        if p.camera:
            L = p.camera
            prm = np.zeros((n, 5))
            pos, quat = np.zeros((n, 3)), np.zeros((n, 4))
            for i in range(n):
                sg = _rng(seeds[i], "camera").choice([-1.0, 1.0], size=3)
                prm[i] = (sg[0] * CAMERA_AZIMUTH_DEG[L], CAMERA_ELEVATION_DEG[L], CAMERA_DISTANCE_SCALE[L],
                          sg[1] * CAMERA_LOCAL_DEG[L], sg[2] * CAMERA_LOCAL_DEG[L])
                pos[i], quat[i] = camera_pose(self.cam_pos0, self.cam_quat0, *prm[i])
            out.update(camera_params=prm, cam_pos=pos, cam_quat=quat)
        if p.robot:
            u = np.zeros((n, 7))
            for i in range(n):
                g = _rng(seeds[i], "robot").standard_normal(7)
                u[i] = g / np.linalg.norm(g)
            out["robot_dir"] = u
        if p.language:
            out["language_variant"] = np.array([_rng(seeds[i], "language").integers(len(self.languages))
                                                for i in range(n)], np.int32)
        if p.light:
            out.update(self._draw_light(seeds))
        if p.background:
            out.update(self._draw_background(seeds))
        if p.noise:
            out["noise_kind"] = np.array([_rng(seeds[i], "noise").integers(len(NOISE_KINDS)) for i in range(n)],
                                         np.int32)
            out["noise_angle"] = np.array([_rng(seeds[i], "noise", 1).uniform(-45.0, 45.0) for i in range(n)])
        return out

    def _draw_light(self, seeds):
        L, m = self.p.light, self.m
        n, nl = seeds.shape[0], m.nlight
        res = {k: np.zeros((n, nl, 3)) for k in ("light_pos", "light_dir", "light_diffuse", "light_specular",
                                                  "light_ambient")}
        res.update(headlight_diffuse=np.zeros((n, 3)), headlight_ambient=np.zeros((n, 3)),
                   headlight_specular=np.zeros((n, 3)), light_factor=np.zeros(n), light_azimuth=np.zeros(n))
        for i in range(n):
            r = _rng(seeds[i], "light")
            f = 1.0 + r.choice([-1.0, 1.0]) * LIGHT_INTENSITY_STEP * L
            az = r.choice([-1.0, 1.0]) * LIGHT_AZIMUTH_DEG[L]
            hue = np.array(LIGHT_HUES[r.integers(len(LIGHT_HUES))])
            tint = (1 - LIGHT_TINT[L]) + LIGHT_TINT[L] * hue
            tilt_axis = r.uniform(0, 2 * math.pi, nl)
            rz = rot_z(math.radians(az))
            for j in range(nl):
                axis = np.array([math.cos(tilt_axis[j]), math.sin(tilt_axis[j]), 0.0])
                tilt = axis_angle_to_mat(axis, math.radians(LIGHT_TILT_DEG[L]))
                res["light_pos"][i, j] = rz @ m.light_pos[j]
                res["light_dir"][i, j] = tilt @ rz @ m.light_dir[j]
                res["light_diffuse"][i, j] = np.clip(f * tint * m.light_diffuse[j], 0, 1)
                res["light_specular"][i, j] = np.clip(f * tint * m.light_specular[j], 0, 1)
                res["light_ambient"][i, j] = np.clip(f * tint * m.light_ambient[j], 0, 1)
            hl = m.vis.headlight
            res["headlight_diffuse"][i] = np.clip(f * tint * np.asarray(hl.diffuse), 0, 1)
            res["headlight_ambient"][i] = np.clip(f * tint * np.asarray(hl.ambient), 0, 1)
            res["headlight_specular"][i] = np.clip(f * tint * np.asarray(hl.specular), 0, 1)
            res["light_factor"][i], res["light_azimuth"][i] = f, az
        return res

    def _draw_background(self, seeds):
        L, m = self.p.background, self.m
        n = seeds.shape[0]
        t_mat, t_rgba = np.zeros(n, np.int32), np.zeros((n, 4))
        nw = max(len(self.wall_geoms), 1)
        w_mat, w_rgba = np.zeros((n, nw), np.int32), np.zeros((n, nw, 4))
        for i in range(n):
            r = _rng(seeds[i], "background")
            colour = r.uniform(0.05, 0.95, 3)
            if L <= 2:
                base = geom_colour(m, self.table_geom)
                t_mat[i] = self.plain_mat
                t_rgba[i] = np.append((1 - BACKGROUND_TINT[L]) * base + BACKGROUND_TINT[L] * colour, 1.0)
            else:
                t_mat[i] = self.table_mats[r.integers(len(self.table_mats))]
                t_rgba[i] = 1.0
            wall_tex = self.wall_mats[r.integers(len(self.wall_mats))]
            for j, g in enumerate(self.wall_geoms):
                w_mat[i, j], w_rgba[i, j] = m.geom_matid[g], m.geom_rgba[g]
                if L == 4:
                    w_mat[i, j] = self.plain_mat
                    w_rgba[i, j] = np.append((1 - BACKGROUND_TINT[4]) * geom_colour(m, g)
                                             + BACKGROUND_TINT[4] * colour, 1.0)
                elif L == 5:
                    w_mat[i, j], w_rgba[i, j] = wall_tex, 1.0
        return {"table_mat": t_mat, "table_rgba": t_rgba, "wall_mat": w_mat, "wall_rgba": w_rgba}

    # -- initial state ------------------------------------------------------------------------------
    def apply_qpos(self, qpos: np.ndarray, pert: dict) -> np.ndarray:
        """float64 [N, nq] initial qpos with the robot / layout families applied."""
        qpos = np.array(qpos, np.float64)
        if self.p.robot:
            qpos[:, self.idx.arm_qpos] = robot.INIT_QPOS[None] + ROBOT_RADIUS_RAD[self.p.robot] * pert["robot_dir"]
        if self.p.layout:
            shifts = np.zeros((qpos.shape[0], max(len(self._regions), 1), 2))
            for i in range(qpos.shape[0]):
                qpos[i], shifts[i] = self._shift_layout(qpos[i], pert["seed"][i])
            pert["layout_shift"] = shifts
        return qpos

    def _layout_plan(self):
        """Which region each movable object follows (directly or through its support); -1 = stays."""
        task, idx = self.task, self.idx
        ws = task.workspace
        pos = {n: k for k, n in enumerate(idx.object_names)}
        region_of, support = {}, {}
        self._regions = []
        for pr in task.init:
            if len(pr.args) != 2 or pr.args[0] not in pos:
                continue                      # unary (Open/Turnon) or a fixture placement
            a, b = pr.args
            if b.startswith(ws + "_") and b[len(ws) + 1:] in task.regions:
                r = b[len(ws) + 1:]
                if r not in self._regions:
                    self._regions.append(r)
                region_of[pos[a]] = self._regions.index(r)
            elif b in pos:
                support[pos[a]] = pos[b]
        follow = np.full(len(idx.object_names), -1, np.int32)
        for k in range(len(idx.object_names)):
            a, seen = k, set()
            while a in support and a not in seen:
                seen.add(a)
                a = support[a]
            follow[k] = region_of.get(a, -1)
        self._follow = follow
        self._base = np.array([k not in support for k in range(len(follow))])   # bodies resting on a surface
        types = dict(task.objects)
        self._radius = np.array([obj_lib.ASSETS[types[n]][0].radius for n in idx.object_names])
        fx = [(f[0], f[1]) for f in task.fixtures]
        self._fix_xy = np.array([self.m.body_pos[idx.body_ids[n]][:2] for n, _ in fx]).reshape(-1, 2)
        self._fix_r = np.array([obj_lib.ASSETS[t][0].radius for _, t in fx]).reshape(-1)

    def _shift_layout(self, q, seed):
        L = self.p.layout
        idx, follow = self.idx, self._follow
        xy0 = np.stack([q[a:a + 2] for a in idx.object_qpos])
        movers = np.flatnonzero(self._base)
        r = _rng(seed, "layout")
        nreg = max(len(self._regions), 1)
        best, best_score = None, -np.inf
        for _ in range(LAYOUT_CANDIDATES):
            phi = r.uniform(0, 2 * math.pi, nreg)
            shift = LAYOUT_SHIFT_M[L] * np.stack([np.cos(phi), np.sin(phi)], -1)
            xy = xy0 + np.where(follow[:, None] >= 0, shift[np.maximum(follow, 0)], 0.0)
            score = self._clearance(xy0, xy, movers)
            if score > best_score:
                best, best_score = shift, score
            if score >= 0:
                break
        q = q.copy()
        for k, a in enumerate(idx.object_qpos):
            if follow[k] >= 0:
                q[a:a + 2] += best[follow[k]]
        return q, best

    def _clearance(self, xy0, xy, movers):
        """min over object pairs (and object-fixture pairs) of new gap - allowed gap (allowed = min(old gap, 0))."""
        pts0 = np.concatenate([xy0[movers], self._fix_xy])
        pts = np.concatenate([xy[movers], self._fix_xy])
        rad = np.concatenate([self._radius[movers], self._fix_r])
        nm = len(movers)
        score = np.inf
        for i in range(nm):
            for j in range(i + 1, len(pts)):
                gap0 = np.linalg.norm(pts0[i] - pts0[j]) - rad[i] - rad[j]
                gap = np.linalg.norm(pts[i] - pts[j]) - rad[i] - rad[j]
                score = min(score, gap - min(gap0, 0.0))
        return score

    @property
    def needs_settle(self) -> bool:
        return bool(self.p.layout)

    # -- rendering ----------------------------------------------------------------------------------
    def overrides(self, pert: dict, i: int) -> list:
        """[(model field, row or None, value)] to set on the MjModel while rendering env i."""
        p, ov = self.p, []
        g = lambda k: np.asarray(pert[k][i])  # noqa: E731
        if p.camera:
            ov += [("cam_pos", self.cam_id, g("cam_pos")), ("cam_quat", self.cam_id, g("cam_quat"))]
        if p.light:
            for k in ("light_pos", "light_dir", "light_diffuse", "light_specular", "light_ambient"):
                ov.append((k, slice(None), g(k)))
            for k in ("diffuse", "ambient", "specular"):
                ov.append((f"vis.headlight.{k}", None, g(f"headlight_{k}")))
        if p.background:
            tg = self.table_geom
            ov += [("geom_matid", tg, int(g("table_mat"))), ("geom_rgba", tg, g("table_rgba"))]
            for j, wg in enumerate(self.wall_geoms):
                ov += [("geom_matid", wg, int(g("wall_mat")[j])), ("geom_rgba", wg, g("wall_rgba")[j])]
        return ov

    def noise(self, images: np.ndarray, pert: dict, t) -> np.ndarray:
        """agentview images uint8 [N, H, W, 3] -> noisy copies (frame randomness from (seed, t))."""
        out = np.empty_like(images)
        kinds, angles, seeds = np.asarray(pert["noise_kind"]), np.asarray(pert["noise_angle"]), np.asarray(pert["seed"])
        t = np.asarray(t).reshape(-1)
        for i in range(images.shape[0]):
            rng = _rng(seeds[i], "noise", 2, int(t[i]))
            out[i] = apply_noise(images[i], NOISE_KINDS[int(kinds[i])], self.p.noise, float(angles[i]), rng)
        return out

    def instruction(self, pert, i: int) -> str:
        if not self.p.language or pert is None:
            return self.languages[0]
        return self.languages[int(np.asarray(pert["language_variant"])[i])]
