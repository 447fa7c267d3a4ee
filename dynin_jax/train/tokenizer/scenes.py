"""Generated tabletop scenes: training and held-out images for the LFQ tokenizer until simulator
renders exist.

A scene is a wall and a table (gradients, wood-like stripes), up to `MAX_OBJECTS` shaded objects
(ellipses, boxes, triangles) with soft shadows, drawn far to near, and sometimes a two-finger
gripper. Edges are anti-aliased from signed distances. Rendering is jax.numpy, jitted and batched
on the accelerator, so data generation costs no host time: `render_scenes(key, batch, size)`.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

MAX_OBJECTS = 6


def _rot(px, py, theta):
    c, s = jnp.cos(theta), jnp.sin(theta)
    return c * px + s * py, -s * px + c * py


def _sdf_ellipse(px, py, r, aspect):
    rx, ry = r * aspect, r / aspect
    n = jnp.sqrt((px / rx) ** 2 + (py / ry) ** 2)
    return (n - 1.0) * jnp.minimum(rx, ry)


def _sdf_box(px, py, half_w, half_h):
    qx, qy = jnp.abs(px) - half_w, jnp.abs(py) - half_h
    outside = jnp.sqrt(jnp.maximum(qx, 0.0) ** 2 + jnp.maximum(qy, 0.0) ** 2)
    return outside + jnp.minimum(jnp.maximum(qx, qy), 0.0)


def _sdf_triangle(px, py, r):
    d = None
    for k in range(3):  # edge normals of an equilateral triangle, inradius r / 2
        a = jnp.pi / 2 + 2 * jnp.pi * k / 3 + jnp.pi
        e = jnp.cos(a) * px + jnp.sin(a) * py
        d = e if d is None else jnp.maximum(d, e)
    return d - 0.5 * r


def _coverage(sdf, size, softness=1.0):
    """Anti-aliased fill: fraction of a pixel inside (sdf in image units, `softness` in pixels)."""
    return jnp.clip(0.5 - sdf * size / softness, 0.0, 1.0)


def _background(key, u, v, size):
    k = jax.random.split(key, 8)
    horizon = jax.random.uniform(k[0], (), minval=0.15, maxval=0.5)
    wall = jax.random.uniform(k[1], (3,), minval=0.3, maxval=0.95)
    table = jax.random.uniform(k[2], (3,), minval=0.15, maxval=0.85)
    wall_img = wall * (0.8 + 0.2 * jnp.clip(v / horizon, 0, 1))[..., None]
    t = jnp.clip((v - horizon) / (1 - horizon), 0, 1)
    freq = jax.random.uniform(k[3], (), minval=3.0, maxval=25.0)
    ang = jax.random.uniform(k[4], (), minval=0.0, maxval=jnp.pi)
    amp = jax.random.uniform(k[5], (), minval=0.0, maxval=0.08)
    phase = jax.random.uniform(k[6], (), minval=0.0, maxval=2 * jnp.pi)
    stripes = amp * jnp.sin(2 * jnp.pi * freq * (u * jnp.cos(ang) + v * jnp.sin(ang)) + phase)
    table_img = table * (0.7 + 0.3 * t + stripes)[..., None]
    edge = 1.0 - 0.35 * _coverage(jnp.abs(v - horizon) - 0.008, size)  # dark table edge
    mix = _coverage(horizon - v, size)[..., None]
    return (mix * table_img + (1 - mix) * wall_img) * edge[..., None], horizon


def _objects(key, horizon):
    k = jax.random.split(key, 9)
    n = MAX_OBJECTS
    cu = jax.random.uniform(k[0], (n,), minval=0.08, maxval=0.92)
    cv = jax.random.uniform(k[1], (n,), minval=horizon + 0.04, maxval=0.96)
    obj = dict(
        present=jax.random.uniform(k[2], (n,)) < 0.75, kind=jax.random.randint(k[3], (n,), 0, 3),
        cu=cu, cv=cv, r=jax.random.uniform(k[4], (n,), minval=0.04, maxval=0.15),
        aspect=jax.random.uniform(k[5], (n,), minval=0.6, maxval=1.5),
        theta=jax.random.uniform(k[6], (n,), minval=0.0, maxval=jnp.pi),
        color=jax.random.uniform(k[7], (n, 3), minval=0.03, maxval=0.97))
    order = jnp.argsort(cv)  # far (small v) first: near objects occlude
    return jax.tree.map(lambda x: x[order], obj)


def render_scene(key, size: int):
    """uint8[size, size, 3]."""
    k_bg, k_obj, k_light, k_grip = jax.random.split(key, 4)
    coords = (jnp.arange(size, dtype=jnp.float32) + 0.5) / size
    v, u = jnp.meshgrid(coords, coords, indexing="ij")
    img, horizon = _background(k_bg, u, v, size)
    light = jax.random.uniform(k_light, (), minval=0.0, maxval=2 * jnp.pi)
    lx, ly = jnp.cos(light), jnp.sin(light)
    obj = _objects(k_obj, horizon)

    def draw(img, o):  # one object: its shadow, then the shaded object (a scan body: compiled once)
        r, aspect = o["r"], o["aspect"]

        def sdf_at(ox, oy):
            px, py = _rot(u - ox, v - oy, o["theta"])
            return jnp.select([o["kind"] == 0, o["kind"] == 1],
                              [_sdf_ellipse(px, py, r, aspect), _sdf_box(px, py, r * aspect, r / aspect)],
                              _sdf_triangle(px, py, r))

        shadow = 0.45 * _coverage(sdf_at(o["cu"] + 0.35 * r * lx, o["cv"] + 0.35 * r * jnp.abs(ly)),
                                  size, softness=4.0) * o["present"]
        img = img * (1 - shadow[..., None])
        shade = jnp.clip(0.85 - 0.35 * ((u - o["cu"]) * lx + (v - o["cv"]) * ly) / r, 0.45, 1.2)
        a = (_coverage(sdf_at(o["cu"], o["cv"]), size) * o["present"])[..., None]
        return (1 - a) * img + a * o["color"] * shade[..., None], None

    img, _ = jax.lax.scan(draw, img, obj)
    img = _gripper(k_grip, img, u, v, size)
    return jnp.round(jnp.clip(img, 0.0, 1.0) * 255.0).astype(jnp.uint8)


def _gripper(key, img, u, v, size):
    k = jax.random.split(key, 5)
    show = jax.random.uniform(k[0], ()) < 0.7
    gu = jax.random.uniform(k[1], (), minval=0.15, maxval=0.85)
    gv = jax.random.uniform(k[2], (), minval=0.3, maxval=0.75)
    opening = jax.random.uniform(k[3], (), minval=0.02, maxval=0.08)
    tone = jax.random.uniform(k[4], (), minval=0.15, maxval=0.75)
    # arm from the top edge, palm, two fingers: centre u, v, half width, half height, grey level
    parts = jnp.stack([jnp.stack([gu, gv / 2, 0.025, gv / 2, tone]),
                       jnp.stack([gu, gv, opening + 0.03, 0.02, tone * 0.8 + 0.1]),
                       jnp.stack([gu - opening - 0.015, gv + 0.06, 0.012, 0.05, tone * 1.2]),
                       jnp.stack([gu + opening + 0.015, gv + 0.06, 0.012, 0.05, tone * 1.2])])

    def draw(img, part):
        cu, cv, hw, hh, c = part
        a = (_coverage(_sdf_box(u - cu, v - cv, hw, hh), size) * show)[..., None]
        shade = (0.9 + 0.25 * (u - cu) / hw)[..., None]
        return (1 - a) * img + a * jnp.clip(c * shade, 0, 1), None

    return jax.lax.scan(draw, img, parts)[0]


@functools.partial(jax.jit, static_argnums=(1, 2))
def render_scenes(key, batch: int, size: int):
    """uint8[batch, size, size, 3]: independent scenes from `key`."""
    return jax.vmap(lambda k: render_scene(k, size))(jax.random.split(key, batch))
