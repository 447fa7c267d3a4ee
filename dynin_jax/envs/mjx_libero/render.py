"""Cameras: `agentview` and `robot0_eye_in_hand` RGB, batched.

CPU path: one `mujoco.Renderer` per (camera size), looping over worlds (offscreen EGL or OSMesa; set
MUJOCO_GL). GPU path: MJX-Warp batch ray tracer (`mjx.create_render_context` / `mjx.render`), only with
`impl='warp'`. Both give MuJoCo's upright picture, then apply the image convention:
  'libero'  : what LIBERO-trained VLAs see: robosuite's OpenGL buffer (upside down) rotated 180 deg by the
              eval scripts (`img[::-1, ::-1]`), i.e. the upright view mirrored left-right;
  'upright' : the camera's true view;  'opengl': robosuite's raw buffer (upside down).
"""

from __future__ import annotations

import atexit
import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from .physics.mjx_backend import load_mjx, put_model_warp, warp_data_sizes

RENDERERS = ("auto", "cpu", "warp")  # EnvConfig.renderer / --renderer

CONVENTIONS = ("libero", "upright", "opengl")
MAX_SIZE = 512          # the scene's offscreen buffer (visual/global offwidth, offheight)
MIN_SIZE = 16


def check_size(size) -> tuple[int, int]:
    if isinstance(size, (int, np.integer)):
        size = (int(size), int(size))
    if (not isinstance(size, (tuple, list)) or len(size) != 2
            or not all(isinstance(s, (int, np.integer)) for s in size)):
        raise ValueError(f"image_size must be an int or (height, width) ints, got {size!r}")
    h, w = int(size[0]), int(size[1])
    if not (MIN_SIZE <= h <= MAX_SIZE and MIN_SIZE <= w <= MAX_SIZE):
        raise ValueError(f"image_size {h}x{w} is outside what the renderer can make "
                         f"({MIN_SIZE}..{MAX_SIZE} pixels a side; LIBERO uses 128x128 or 256x256)")
    return h, w


def apply_convention(img_nhwc, convention: str):
    if convention == "upright":
        return img_nhwc
    if convention == "libero":
        return img_nhwc[:, :, ::-1]
    if convention == "opengl":
        return img_nhwc[:, ::-1]
    raise ValueError(f"image_convention must be one of {CONVENTIONS}, got {convention!r}")


def _gl_hint() -> str:
    return ("offscreen rendering needs EGL or OSMesa: set MUJOCO_GL=egl (GPU or Mesa llvmpipe) or "
            "MUJOCO_GL=osmesa (apt-get install libosmesa6) before importing mujoco; without OpenGL, render with "
            "MJX-Warp: make(..., renderer='warp') (pip install 'mujoco-mjx[warp]'), or evaluate.py --renderer warp")


def gl_available() -> bool:
    """True if a 16x16 offscreen context can be made (cached per process)."""
    global _GL_OK
    if _GL_OK is None:
        try:
            m = mujoco.MjModel.from_xml_string("<mujoco><worldbody><geom size='1'/></worldbody></mujoco>")
            r = mujoco.Renderer(m, 16, 16)
            d = mujoco.MjData(m)
            mujoco.mj_forward(m, d)
            r.update_scene(d)
            r.render()
            _keep(r)
            _GL_OK = True
        except Exception:  # noqa: BLE001 - any GL failure means "not available"
            _GL_OK = False
    return _GL_OK


_GL_OK = None
_KEEP: list = []     # renderers live until exit; closed there while the GL modules still exist


def _keep(renderer):
    """Registers the closer after mujoco's own EGL atexit hook (which terminates the display), so ours runs first."""
    if not _KEEP:
        atexit.register(_close_renderers)
    _KEEP.append(renderer)


def _close_renderers():
    while _KEEP:
        r = _KEEP.pop()
        try:
            r.close()
        except Exception:  # noqa: BLE001 - EGL teardown errors at exit are harmless
            pass


class CPURenderer:
    """Renders MjData worlds one at a time. cameras: names; size: (H, W)."""

    def __init__(self, model, cameras, size, convention="libero"):
        if convention not in CONVENTIONS:
            raise ValueError(f"image_convention must be one of {CONVENTIONS}, got {convention!r}")
        self.h, self.w = check_size(size)
        self.cameras, self.convention = tuple(cameras), convention
        if not gl_available():
            raise RuntimeError(f"no OpenGL context (MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}): {_gl_hint()}")
        for c in self.cameras:
            if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, c) < 0:
                raise ValueError(f"unknown camera {c!r}")
        self._m = model
        self._r = mujoco.Renderer(model, self.h, self.w)
        _keep(self._r)

    def render(self, datas, overrides=None) -> dict:
        """datas: list of MjData with current kinematics -> {camera: uint8[N, H, W, 3]}.

        overrides: optional list (one per world) of [(model field, row, value)] set on the model while that
        world is drawn (per-env cameras, lights, materials: see perturb.Perturber.overrides), then restored.
        """
        out = {c: np.empty((len(datas), self.h, self.w, 3), np.uint8) for c in self.cameras}
        for i, d in enumerate(datas):
            ov = overrides[i] if overrides is not None else None
            saved = None
            if ov:
                saved = apply_overrides(self._m, ov)
                mujoco.mj_camlight(self._m, d)
            try:
                for c in self.cameras:
                    self._r.update_scene(d, camera=c)
                    out[c][i] = self._r.render()
            finally:
                if saved is not None:
                    apply_overrides(self._m, saved)
                    mujoco.mj_camlight(self._m, d)
        return {c: np.ascontiguousarray(apply_convention(v, self.convention)) for c, v in out.items()}


def _field(model, name):
    """(array, row-indexable) for 'cam_pos' or 'vis.headlight.diffuse'."""
    obj = model
    for part in name.split("."):
        obj = getattr(obj, part)
    return obj


def apply_overrides(model, overrides) -> list:
    """Sets [(field, row, value)] on an MjModel in place; returns the overrides that restore the old values.
    row None = the whole field (e.g. 'vis.headlight.ambient'); else an int or slice into its first axis."""
    saved = []
    for name, row, value in overrides:
        arr = _field(model, name)
        if row is None:
            saved.append((name, None, np.array(arr, copy=True)))
            arr[...] = value
        else:
            saved.append((name, row, np.array(arr[row], copy=True)))
            arr[row] = value
    return saved[::-1]


class WarpBatchRenderer:  # pragma: no cover - needs warp-lang and a CUDA GPU
    """MJX-Warp batch renderer for impl='warp' worlds: call inside jit on batched Data."""

    def __init__(self, model, cameras, size, num_envs, convention="libero", depth=False):
        mjx = load_mjx()
        self.h, self.w = check_size(size)
        self.convention = convention
        self.cam_ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, c) for c in cameras]
        self.cameras = tuple(cameras)
        self.rc = mjx.create_render_context(model, num_envs, cam_res=(self.w, self.h), render_rgb=True,
                                            render_depth=depth, use_textures=True, use_shadows=False,
                                            enabled_geom_groups=[0, 1, 2])

    def render(self, m, d):
        """Batched (warp) Data -> ({camera: uint8[N, H, W, 3]}, d)."""
        mjx = load_mjx()
        rc = self.rc.pytree()
        d = mjx.refit_bvh(m, d, rc)
        rgb, _, d = mjx.render(m, d, rc)
        out = {}
        for c, cid in zip(self.cameras, self.cam_ids):
            img = (jnp.clip(mjx.get_rgb(rc, cid, rgb), 0.0, 1.0) * 255).astype(jnp.uint8)
            out[c] = apply_convention(img, self.convention)
        return out, d

    def depth(self, m, d, depth_scale: float = 10.0):
        """Batched Data -> ({camera: float32[N, H, W] metres}, d) (upright view; needs depth=True)."""
        mjx = load_mjx()
        rc = self.rc.pytree()
        d = mjx.refit_bvh(m, d, rc)
        _, depth, d = mjx.render(m, d, rc)
        return {c: mjx.get_depth(rc, cid, depth, depth_scale)[..., 0] * depth_scale
                for c, cid in zip(self.cameras, self.cam_ids)}, d


class WarpStateRenderer:  # pragma: no cover - needs warp-lang (CUDA GPU for speed; runs on CPU, slowly)
    """C MuJoCo states rendered by the MJX-Warp batch renderer: physics stays on the CPU (C backend), frames
    come from the accelerator, for GPU machines without OpenGL. Joint positions fix the whole scene pose
    (no mocap bodies), so qpos is all a frame needs."""

    def __init__(self, model, cameras, size, num_envs, convention="libero"):
        mjx = load_mjx()
        if model.nmocap:
            raise NotImplementedError(f"the state renderer poses scenes from qpos only; this model has "
                                      f"{model.nmocap} mocap bodies")
        self.n, self.nq = int(num_envs), int(model.nq)
        self.cameras = tuple(cameras)
        m = put_model_warp(model)
        d0 = mjx.make_data(model, impl="warp", **warp_data_sizes(self.n))
        inner = WarpBatchRenderer(model, cameras, size, self.n, convention)
        self._dtype = np.dtype(d0.qpos.dtype)

        def frames(qpos):
            d = jax.vmap(lambda q: mjx.forward(m, d0.replace(qpos=q)))(qpos)
            return inner.render(m, d)[0]
        self._frames = jax.jit(frames)

    def render_qpos(self, qpos) -> dict:
        """qpos float[K, nq] (any K: rendered in batches of num_envs) -> {camera: uint8[K, H, W, 3]}."""
        qpos = np.asarray(qpos, self._dtype)
        if qpos.ndim != 2 or qpos.shape[1] != self.nq or not len(qpos):
            raise ValueError(f"qpos must be float[K, {self.nq}] with K >= 1, got {list(qpos.shape)}")
        k = len(qpos)
        pad = (-k) % self.n
        if pad:
            qpos = np.concatenate([qpos, np.repeat(qpos[-1:], pad, axis=0)])
        parts = [self._frames(qpos[i:i + self.n]) for i in range(0, len(qpos), self.n)]
        return {c: np.concatenate([np.asarray(p[c]) for p in parts])[:k] for c in self.cameras}
