"""Array-namespace helpers: the same function body runs on numpy arrays (C backend) and jax arrays (MJX)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def namespace(*arrays):
    """jax.numpy if any argument is a jax array (or tracer), else numpy."""
    for a in arrays:
        if type(a).__module__.startswith(("jax", "jaxlib")):
            return jnp
    return np


def merge_rows(mask, new, old):
    """Pytree of [N, ...] arrays (numpy or jax, also under jit): row j from `new` where mask[j] (bool[N]),
    else from `old`. Leaves without the leading N axis (MJX-Warp's shared buffers) are taken from `old`."""
    n = np.shape(mask)[0]

    def pick(a, b):
        if np.ndim(a) == 0 or np.shape(a)[0] != n:
            return b
        x = namespace(a, b, mask)
        m = x.asarray(mask)
        return x.where(m.reshape(m.shape + (1,) * (x.ndim(a) - 1)), a, b)
    return jax.tree.map(pick, new, old)


def cross(xp, a, b):
    return xp.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
                     a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                     a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], axis=-1)


def skew(xp, v):
    z = xp.zeros_like(v[..., 0])
    return xp.stack([xp.stack([z, -v[..., 2], v[..., 1]], -1),
                     xp.stack([v[..., 2], z, -v[..., 0]], -1),
                     xp.stack([-v[..., 1], v[..., 0], z], -1)], -2)


def axis_angle_to_mat(xp, v):
    """Rodrigues: float[..., 3] axis-angle -> float[..., 3, 3]."""
    theta = xp.sqrt(xp.sum(v * v, axis=-1))
    k = v / xp.maximum(theta, 1e-12)[..., None]
    kk = skew(xp, k)
    s, c = xp.sin(theta)[..., None, None], xp.cos(theta)[..., None, None]
    eye = xp.broadcast_to(xp.eye(3, dtype=v.dtype), kk.shape)
    return eye + s * kk + (1.0 - c) * (kk @ kk)


def mat_to_quat(xp, r):
    """Rotation matrices float[..., 3, 3] -> unit quaternions (w, x, y, z) with w >= 0 (branch-free)."""
    m00, m11, m22 = r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]
    w = 0.5 * xp.sqrt(xp.maximum(1.0 + m00 + m11 + m22, 0.0))
    x = 0.5 * xp.sqrt(xp.maximum(1.0 + m00 - m11 - m22, 0.0)) * xp.sign(r[..., 2, 1] - r[..., 1, 2] + 1e-30)
    y = 0.5 * xp.sqrt(xp.maximum(1.0 - m00 + m11 - m22, 0.0)) * xp.sign(r[..., 0, 2] - r[..., 2, 0] + 1e-30)
    z = 0.5 * xp.sqrt(xp.maximum(1.0 - m00 - m11 + m22, 0.0)) * xp.sign(r[..., 1, 0] - r[..., 0, 1] + 1e-30)
    q = xp.stack([w, x, y, z], axis=-1)
    return q / xp.sqrt(xp.sum(q * q, axis=-1, keepdims=True))


def quat_to_axis_angle(xp, q):
    """Unit quaternions (w, x, y, z) -> axis-angle float[..., 3] (robosuite's quat2axisangle)."""
    w = xp.clip(q[..., 0], -1.0, 1.0)
    den = xp.sqrt(xp.maximum(1.0 - w * w, 0.0))
    angle = 2.0 * xp.arccos(w)
    scale = xp.where(den > 1e-8, angle / xp.maximum(den, 1e-8), 0.0)
    return q[..., 1:] * scale[..., None]


def rotation_error(xp, r_goal, r):
    """robosuite's orientation_error: 0.5 * sum_i r_i x r*_i over rotation-matrix columns; float[..., 3]."""
    return 0.5 * sum(cross(xp, r[..., :, i], r_goal[..., :, i]) for i in range(3))


def yaw_of(xp, r):
    """Heading of a body's x axis in the world xy plane."""
    return xp.arctan2(r[..., 1, 0], r[..., 0, 0])
