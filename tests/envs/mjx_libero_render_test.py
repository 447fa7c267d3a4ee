"""Cameras on the CPU path (mujoco.Renderer over EGL/OSMesa); skipped where no GL context can be made."""

import jax
import numpy as np
import pytest

from dynin_jax.envs import mjx_libero
from dynin_jax.envs.mjx_libero import render

needs_gl = pytest.mark.skipif(not render.gl_available(), reason="no offscreen OpenGL (set MUJOCO_GL=egl|osmesa)")
CAMS = ("agentview", "robot0_eye_in_hand")


@needs_gl
@pytest.mark.parametrize("size", [128, 256])
def test_both_cameras_batched(size):
    env = mjx_libero.make("libero_object/0", num_envs=2, cameras=CAMS, image_size=size)
    state = env.reset(jax.random.split(jax.random.key(0), 2), init_ids=[0, 1])
    state, obs, *_ = env.step(state, np.zeros((2, 7), np.float32))
    for c in CAMS:
        img = obs[f"{c}_image"]
        assert img.shape == (2, size, size, 3) and img.dtype == np.uint8
        assert img.std() > 10                                     # a scene, not a blank buffer
    assert not np.array_equal(obs["agentview_image"][0], obs["agentview_image"][1])   # different layouts


@needs_gl
def test_step_without_render_leaves_images_out_and_the_physics_unchanged():
    env = mjx_libero.make("libero_spatial/0", num_envs=2, cameras=("agentview",), image_size=32)
    keys = jax.random.split(jax.random.key(0), 2)
    a = np.full((2, 7), 0.3, np.float32)
    s1, obs1, *_ = env.step(env.reset(keys, init_ids=[0, 1]), a)
    s2, obs2, *_ = env.step(env.reset(keys, init_ids=[0, 1]), a, render=False)
    assert "agentview_image" in obs1 and "agentview_image" not in obs2
    np.testing.assert_array_equal(np.asarray(s1.physics), np.asarray(s2.physics))
    np.testing.assert_array_equal(obs1["state"], obs2["state"])


@needs_gl
def test_conventions_are_flips_of_the_upright_view():
    kw = dict(num_envs=1, cameras=("agentview",), image_size=64)
    imgs = {}
    for conv in render.CONVENTIONS:
        env = mjx_libero.make("libero_spatial/0", image_convention=conv, **kw)
        imgs[conv] = env.render(env.reset(jax.random.key(0), init_ids=[0]))["agentview_image"][0]
    np.testing.assert_array_equal(imgs["libero"], imgs["upright"][:, ::-1])
    np.testing.assert_array_equal(imgs["opengl"], imgs["upright"][::-1])


@needs_gl
def test_render_without_cameras_is_an_error():
    env = mjx_libero.make("libero_spatial/0")
    with pytest.raises(ValueError, match="no cameras configured"):
        env.render(env.reset(jax.random.key(0)))
    with pytest.raises(ValueError, match="image_convention must be one of"):
        mjx_libero.make("libero_spatial/0", cameras=("agentview",), image_convention="flipped")


def _warp():
    from dynin_jax.envs.mjx_libero.physics_mjx import warp_available
    return warp_available()


@pytest.mark.slow
@needs_gl
@pytest.mark.skipif(not _warp(), reason="MJX-Warp batch renderer needs warp-lang (runs on CPU or CUDA)")
def test_warp_and_cpu_renderers_agree_on_object_masks():
    """Same world through both paths: the pixels nearer than 3 m (robot, table, objects) overlap (IoU > 0.9)."""
    import mujoco
    from mujoco import mjx

    env = mjx_libero.make("libero_spatial/0", num_envs=1, backend="mjx", impl="warp")
    state = env.reset(jax.random.key(0), init_ids=[0])
    rend = render.WarpBatchRenderer(env.model, ("agentview",), 128, 1, depth=True)
    depth_w, _ = jax.jit(lambda d: rend.depth(env.physics.m, d))(state.physics)
    host = mjx.get_data(env.model, jax.device_get(state.physics))
    host = host[0] if isinstance(host, list) else host
    r = mujoco.Renderer(env.model, 128, 128)
    r.enable_depth_rendering()
    r.update_scene(host, camera="agentview")
    depth_c = r.render()
    mask_w, mask_c = np.asarray(depth_w["agentview"][0]) < 3.0, depth_c < 3.0
    iou = (mask_w & mask_c).sum() / max((mask_w | mask_c).sum(), 1)
    assert iou > 0.9, iou
