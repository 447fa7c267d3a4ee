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
    from dynin_jax.envs.mjx_libero.physics.mjx_backend import warp_available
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


@pytest.mark.slow
@pytest.mark.skipif(not _warp(), reason="MJX-Warp batch renderer needs warp-lang (runs on CPU or CUDA)")
def test_c_physics_with_the_warp_state_renderer():
    """backend='c', renderer='warp': the frames of a C state equal the MJX-Warp env's own frames of the same
    initial state, batches larger than num_envs render in chunks, and bad qpos shapes are named."""
    kw = dict(cameras=("agentview", "robot0_eye_in_hand"), image_size=64, init="fixed")
    c_env = mjx_libero.make("libero_spatial/0", num_envs=2, backend="c", renderer="warp", **kw)
    w_env = mjx_libero.make("libero_spatial/0", num_envs=2, backend="mjx", impl="warp", **kw)
    keys = jax.random.split(jax.random.key(0), 2)
    c_state = c_env.reset(keys, init_ids=[0, 1])
    w_state = w_env.reset(keys, init_ids=[0, 1])
    c_obs, w_obs = c_env.observe(c_state), w_env.observe(w_state)
    for k in ("agentview_image", "robot0_eye_in_hand_image"):
        a, b = np.asarray(c_obs[k]).astype(int), np.asarray(w_obs[k]).astype(int)
        assert a.shape == (2, 64, 64, 3) and a.std() > 10
        assert np.abs(a - b).mean() < 1.0, k
    assert np.abs(np.asarray(c_obs["agentview_image"][0], int) - c_obs["agentview_image"][1]).mean() > 0.5
    rend = c_env._renderer
    q = np.asarray(c_state.ro.qpos)
    three = rend.render_qpos(np.concatenate([q, q[:1]]))["agentview"]    # 3 states, batches of 2
    np.testing.assert_array_equal(three[:2], np.asarray(c_obs["agentview_image"]))
    np.testing.assert_array_equal(three[2], three[0])
    act = np.zeros((2, 7), np.float32)
    act[:, 2] = 1.0                                                       # move the hand up
    s2 = c_state
    for _ in range(5):
        s2, obs2, *_ = c_env.step(s2, act)
    assert np.abs(np.asarray(obs2["robot0_eye_in_hand_image"], int) - c_obs["robot0_eye_in_hand_image"]).mean() > 1
    with pytest.raises(ValueError, match=r"qpos must be float\[K, "):
        rend.render_qpos(q[:, :3])
    with pytest.raises(ValueError, match="renderer must be"):
        mjx_libero.make("libero_spatial/0", renderer="opengl")


@pytest.mark.slow
@pytest.mark.skipif(not _warp(), reason="MJX-Warp batch renderer needs warp-lang (runs on CPU or CUDA)")
def test_warp_graph_mode_none_renders_the_same_frames(monkeypatch):
    """DYNIN_WARP_GRAPH_MODE=none (no CUDA-graph capture) changes how kernels launch, not what they draw."""
    kw = dict(cameras=("agentview",), image_size=32, init="fixed")
    frames = {}
    for mode in ("warp", "none"):
        monkeypatch.setenv("DYNIN_WARP_GRAPH_MODE", mode)
        env = mjx_libero.make("libero_spatial/0", num_envs=1, backend="c", renderer="warp", **kw)
        frames[mode] = np.asarray(env.observe(env.reset(jax.random.key(0), init_ids=[0]))["agentview_image"])
    assert frames["warp"].std() > 10
    np.testing.assert_array_equal(frames["none"], frames["warp"])
