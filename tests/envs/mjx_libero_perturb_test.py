"""LIBERO-Plus perturbations: each family changes what it claims and nothing else (C backend, tiny images)."""

import math

import jax
import numpy as np
import pytest
from scipy import ndimage
from scipy.spatial.transform import Rotation

from dynin_jax.envs import mjx_libero  # sets MUJOCO_GL before mujoco is imported
from dynin_jax.envs.mjx_libero import perturb, render
from dynin_jax.envs.mjx_libero.scene import robot
from dynin_jax.envs.mjx_libero.tasks import instructions
from dynin_jax.envs.mjx_libero.perturb import Perturbation, parse_perturb

import mujoco  # noqa: E402,I001

needs_gl = pytest.mark.skipif(not render.gl_available(), reason="no offscreen OpenGL (set MUJOCO_GL=egl|osmesa)")
TASK = "libero_spatial/3"          # bowl_1 on the cookie box (stacked), bowl_2 on the cabinet (a fixture site)
CAMS = ("agentview", "robot0_eye_in_hand")
SIZE = 48
IDS = [0, 1]


def _keys(seed=0, n=2):
    return jax.random.split(jax.random.key(seed), n)


def _make(perturb=None, **kw):
    kw = {"num_envs": 2, "cameras": CAMS, "image_size": SIZE, "image_convention": "upright", **kw}
    return mjx_libero.make(TASK, perturb=perturb, **kw)


def _run(env, seed=0):
    st = env.reset(_keys(seed), init_ids=IDS)
    return st, env.render(st)


@pytest.fixture(scope="module")
def base():
    env = _make()
    st, img = _run(env)
    return env, st, img


# ---- parsing / config -------------------------------------------------------------------------------------

def test_parse_perturb_and_errors():
    assert parse_perturb("camera=2,light=1") == Perturbation(camera=2, light=1)
    assert parse_perturb(" noise=5 , layout=3 ") == Perturbation(noise=5, layout=3)
    assert parse_perturb("") == Perturbation() and parse_perturb("none") == Perturbation() and not Perturbation()
    assert parse_perturb("camera=2,light=1").active == ("camera", "light")
    assert str(parse_perturb("light=1,camera=2")) == "camera=2,light=1"
    with pytest.raises(ValueError, match="unknown perturbation family 'lighting'.*families: camera, robot"):
        parse_perturb("lighting=2")
    with pytest.raises(ValueError, match=r"'camera' needs a level 0..5.*'camera=9'"):
        parse_perturb("camera=9")
    with pytest.raises(ValueError, match="'noise' needs a level"):
        parse_perturb("noise")
    with pytest.raises(ValueError, match="given twice"):
        parse_perturb("light=1,light=2")
    with pytest.raises(ValueError, match="level for 'robot' must be an int in 0..5"):
        Perturbation(robot=6)
    assert set(perturb.FAMILIES) == {"camera", "robot", "language", "light", "background", "noise", "layout"}


def test_describe_reports_the_level_magnitudes():
    d = perturb.describe(parse_perturb("camera=2,robot=3,layout=5,noise=1,light=4,background=3,language=4"))
    assert d["camera"]["azimuth_deg"] == 30 and d["camera"]["distance_scale"] == 1.4
    assert d["camera"]["elevation_deg"] == 6 and d["camera"]["roll_deg"] == 4
    assert d["robot"]["joint_offset_norm_rad"] == pytest.approx(0.3)
    assert [perturb.describe(Perturbation(layout=k))["layout"]["region_shift_m"] for k in range(1, 6)] == \
        [0.009, 0.019, 0.028, 0.037, 0.046]                      # LIBERO-Plus median region shifts
    assert d["noise"]["kinds"]["gaussian_blur"]["sigma_px"] == 2.0  # sub-level 2 of 10 at 256 px
    assert d["light"]["intensity_factor"] == (0.4, 1.6)
    assert d["language"]["rewrite"] == "indirect track" and d["background"]["table"] == "texture"
    assert perturb.describe(Perturbation()) == {}


# ---- default path -----------------------------------------------------------------------------------------

@needs_gl
def test_no_perturbation_is_the_default_path(base):
    env0, st0, img0 = base
    assert env0.cfg.perturb is None and st0.pert is None
    # the env's images are MuJoCo's own render of the state (no override left on the model)
    m = env0.model
    d = mujoco.MjData(m)
    r = mujoco.Renderer(m, SIZE, SIZE)
    for i in range(2):
        d.qpos[:] = st0.ro.qpos[i]
        mujoco.mj_forward(m, d)
        for c in CAMS:
            r.update_scene(d, camera=c)
            np.testing.assert_array_equal(r.render(), img0[f"{c}_image"][i])
    r.close()
    for p in (Perturbation(), "none"):
        env = _make(p)
        assert env.cfg.perturb is None
        st, img = _run(env)
        np.testing.assert_array_equal(st.ro.qpos, st0.ro.qpos)
        for k in img0:
            np.testing.assert_array_equal(img[k], img0[k])
    # language alone changes the words, not the scene
    env = _make("language=3")
    st, img = _run(env)
    np.testing.assert_array_equal(st.ro.qpos, st0.ro.qpos)
    for k in img0:
        np.testing.assert_array_equal(img[k], img0[k])
    assert env.instruction == instructions.get(env.task, "commonsense") != env0.instruction


# ---- camera -----------------------------------------------------------------------------------------------

def _expected_camera(pos, quat_wxyz, az, el, scale, roll, tilt):
    """Independent recomputation with scipy rotations (scipy quats are x, y, z, w)."""
    pivot = np.array([0.0, 0.0, 0.8])
    g = Rotation.from_euler("z", az, degrees=True) * Rotation.from_euler("y", -el, degrees=True)
    p = pivot + scale * g.apply(np.asarray(pos) - pivot)
    q = np.asarray(quat_wxyz)
    r = g * Rotation.from_quat([q[1], q[2], q[3], q[0]]) * Rotation.from_euler("z", roll, degrees=True) \
        * Rotation.from_euler("y", tilt, degrees=True)
    return p, r.as_matrix()


@needs_gl
def test_camera_moves_agentview_only_by_the_stated_angles(base):
    env0, st0, img0 = base
    env = _make("camera=3")
    st, img = _run(env)
    m = env.model
    cid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, "agentview")
    pos0, quat0 = m.cam_pos[cid].copy(), m.cam_quat[cid].copy()
    prm = st.pert["camera_params"]
    np.testing.assert_allclose(np.abs(prm), [[45, 9, 1.6, 6, 6]] * 2)
    d = mujoco.MjData(m)
    d.qpos[:] = st.ro.qpos[0]
    mujoco.mj_forward(m, d)
    wrist = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, "robot0_eye_in_hand")
    wrist0 = d.cam_xpos[wrist].copy(), d.cam_xmat[wrist].copy()
    for i in range(2):
        ov = env._perturber.overrides(st.pert, i)
        assert {f for f, *_ in ov} == {"cam_pos", "cam_quat"} and {r for _, r, _ in ov} == {cid}
        saved = render.apply_overrides(m, ov)
        mujoco.mj_camlight(m, d)
        p_exp, r_exp = _expected_camera(pos0, quat0, *prm[i])
        np.testing.assert_allclose(d.cam_xpos[cid], p_exp, atol=1e-9)
        np.testing.assert_allclose(d.cam_xmat[cid].reshape(3, 3), r_exp, atol=1e-9)
        np.testing.assert_array_equal(d.cam_xpos[wrist], wrist0[0])
        np.testing.assert_array_equal(d.cam_xmat[wrist], wrist0[1])
        # geometric checks of the orbit: pivot distance scaled, azimuth about the pivot changed by az
        pivot = np.array([0.0, 0.0, 0.8])
        assert np.linalg.norm(p_exp - pivot) == pytest.approx(1.6 * np.linalg.norm(pos0 - pivot))
        ang = math.degrees(math.atan2(p_exp[1], p_exp[0]) - math.atan2(pos0[1], pos0[0]))
        assert ang == pytest.approx(prm[i][0], abs=1e-6)
        render.apply_overrides(m, saved)
    np.testing.assert_array_equal(m.cam_pos[cid], pos0)            # model restored after rendering
    many = env._perturber.draw(_keys(5, 32))["camera_params"]        # signs drawn per env from the keys
    assert set(many[:, 0]) == {-45.0, 45.0} and set(many[:, 3]) == {-6.0, 6.0}
    np.testing.assert_array_equal(env._perturber.draw(_keys(0))["camera_params"], prm)
    np.testing.assert_array_equal(st.ro.qpos, st0.ro.qpos)
    np.testing.assert_array_equal(img["robot0_eye_in_hand_image"], img0["robot0_eye_in_hand_image"])
    assert np.abs(img["agentview_image"].astype(int) - img0["agentview_image"]).mean() > 5


def test_camera_pose_zero_is_identity():
    q = np.array([0.6380, 0.3048, 0.3048, 0.6380])
    q = q / np.linalg.norm(q)
    p, q2 = perturb.camera_pose([0.6586, 0, 1.6104], q, 0, 0, 1.0, 0, 0)
    np.testing.assert_allclose(p, [0.6586, 0, 1.6104], atol=1e-12)
    np.testing.assert_allclose(abs(np.dot(q, q2)), 1.0, atol=1e-12)


# ---- light ------------------------------------------------------------------------------------------------

@needs_gl
def test_light_changes_light_fields_only(base):
    env0, st0, img0 = base
    env = _make("light=4")
    st, img = _run(env)
    m = env.model
    for i in range(2):
        ov = env._perturber.overrides(st.pert, i)
        assert all(f.startswith(("light_", "vis.headlight.")) for f, *_ in ov)
        f = st.pert["light_factor"][i]
        assert f == pytest.approx(1 - 0.6) or f == pytest.approx(1 + 0.6)
        # intensity scaled by f, tint is a convex mix toward a hue (each channel factor within [1 - 0.32, 1])
        ratio = st.pert["light_diffuse"][i] / (f * m.light_diffuse)
        ok = (ratio >= 1 - perturb.LIGHT_TINT[4] - 1e-9) & (ratio <= 1 + 1e-9)
        assert np.all(ok | (st.pert["light_diffuse"][i] >= 1.0))          # or clipped at 1
        # positions rotated about z by the drawn azimuth: same height and radius
        lp = st.pert["light_pos"][i]
        np.testing.assert_allclose(lp[:, 2], m.light_pos[:, 2])
        np.testing.assert_allclose(np.linalg.norm(lp[:, :2], axis=1), np.linalg.norm(m.light_pos[:, :2], axis=1))
        assert abs(st.pert["light_azimuth"][i]) == 72
    np.testing.assert_array_equal(st.ro.qpos, st0.ro.qpos)
    assert np.abs(img["agentview_image"].astype(int) - img0["agentview_image"]).mean() > 3
    m0 = env0.model
    np.testing.assert_array_equal(m.light_diffuse, m0.light_diffuse)   # restored after rendering


# ---- background -------------------------------------------------------------------------------------------

def _segmentation(env, qpos):
    m = env.model
    d = mujoco.MjData(m)
    d.qpos[:] = qpos
    mujoco.mj_forward(m, d)
    r = mujoco.Renderer(m, SIZE, SIZE)
    r.enable_segmentation_rendering()
    r.update_scene(d, camera="agentview")
    seg = r.render()[..., 0].copy()
    r.close()
    return seg


@needs_gl
@pytest.mark.parametrize("level", [1, 5])
def test_background_changes_only_table_and_wall_pixels(base, level):
    env0, st0, img0 = base
    env = _make(f"background={level}")
    st, img = _run(env)
    table, walls = perturb.background_geoms(env.model)
    assert env.model.geom(table).name == "table_top" and len(walls) == 1
    for i in range(2):
        ov = env._perturber.overrides(st.pert, i)
        assert {f for f, *_ in ov} <= {"geom_matid", "geom_rgba"} and {r for _, r, _ in ov} <= {table, *walls}
    np.testing.assert_array_equal(st.ro.qpos, st0.ro.qpos)
    a, a0 = img["agentview_image"].astype(int), img0["agentview_image"].astype(int)
    for i in range(2):
        seg = _segmentation(env, st.ro.qpos[i])
        bg = np.isin(seg, [table, *walls])
        near_bg = ndimage.binary_dilation(bg, iterations=1)           # anti-aliased edges blend colours
        assert np.abs(a[i] - a0[i])[~near_bg].max() == 0
        assert np.abs(a[i] - a0[i])[bg].mean() > 5
        if level == 5:                                                 # the wall is retextured too
            assert np.abs(a[i] - a0[i])[np.isin(seg, walls)].mean() > 5


# ---- sensor noise -----------------------------------------------------------------------------------------

def _laplacian_var(img):
    g = img.astype(np.float64).mean(-1)
    return ndimage.laplace(g).var()


@needs_gl
def test_noise_on_agentview_only_and_deterministic(base):
    env0, st0, img0 = base
    env = _make("noise=3")
    st, img = _run(env)
    np.testing.assert_array_equal(img["robot0_eye_in_hand_image"], img0["robot0_eye_in_hand_image"])
    assert np.abs(img["agentview_image"].astype(int) - img0["agentview_image"]).mean() > 1
    _, img_again = _run(env)
    np.testing.assert_array_equal(img["agentview_image"], img_again["agentview_image"])
    kinds = env._perturber.draw(_keys(5, 64))["noise_kind"]
    assert set(kinds.tolist()) == set(range(5))                       # all five kinds get drawn


def test_noise_kinds_statistics():
    rng = np.random.default_rng(0)
    img = (rng.random((64, 64, 3)) * 255).astype(np.uint8)
    img[16:48, 16:48] = 30                                             # an edge and a flat patch
    hf0 = _laplacian_var(img)
    for kind in perturb.NOISE_KINDS:
        out = perturb.apply_noise(img, kind, 2, 20.0, np.random.default_rng(1))
        assert out.shape == img.shape and out.dtype == np.uint8
        if kind in ("motion_blur", "gaussian_blur", "zoom_blur"):
            assert _laplacian_var(out) < 0.5 * hf0, kind              # blurs remove high frequencies
        if kind == "glass_blur":                                       # scrambles locally, keeps the colours
            assert abs(out.mean() - img.mean()) < 3 and np.abs(out.astype(int) - img).mean() > 10
    # Gaussian blur: the image mean is kept, the variance drops, and more so at higher levels
    g1, g5 = (perturb.apply_noise(img, "gaussian_blur", L, 0.0, None) for L in (1, 5))
    assert abs(g1.mean() - img.mean()) < 2 and g5.var() < g1.var() < img.var()
    # motion blur kernel: normalised, along the stated angle
    k = perturb.motion_kernel(6.0, 3.0, 0.0)
    assert k.sum() == pytest.approx(1.0)
    c = k.shape[0] // 2
    assert k[c, c:].sum() > 0.99 and k[:c].sum() == 0 and k[c + 1:].sum() == 0   # ray to the right at 0 deg
    k90 = perturb.motion_kernel(6.0, 3.0, 90.0)
    assert k90[:c + 1, c].sum() > 0.99                                          # straight up at 90 deg
    # a constant image stays constant under zoom blur
    flat = np.full((32, 32, 3), 100, np.uint8)
    np.testing.assert_array_equal(perturb.zoom_blur(flat, 1.3), flat)
    # fog lowers contrast and lays a smooth (low-frequency) veil over a flat image
    halves = np.zeros((32, 32, 3), np.uint8)
    halves[:, 16:] = 255
    assert perturb.fog(halves, 2.0, np.random.default_rng(0)).std() < 0.7 * halves.std()
    veil = perturb.fog(flat, 2.0, np.random.default_rng(0)).astype(np.float64)
    assert veil.std() > 2 and _laplacian_var(veil) < 0.2 * veil.var()


# ---- robot initial state ------------------------------------------------------------------------------------

def test_robot_init_is_q0_plus_r_u():
    env = mjx_libero.make(TASK, num_envs=2, perturb="robot=3")
    env0 = mjx_libero.make(TASK, num_envs=2)
    st, st0 = env.reset(_keys(), init_ids=IDS), env0.reset(_keys(), init_ids=IDS)
    arm = env.index.arm_qpos
    dq = st.ro.qpos[:, arm] - robot.INIT_QPOS
    np.testing.assert_allclose(np.linalg.norm(dq, axis=1), 0.3, atol=1e-12)
    assert not np.allclose(dq[0], dq[1])                               # a direction per env
    np.testing.assert_array_equal(st.q_null, st.ro.qpos[:, arm])       # the null-space target follows
    other = np.setdiff1d(np.arange(env.model.nq), arm)
    np.testing.assert_array_equal(st.ro.qpos[:, other], st0.ro.qpos[:, other])
    again = env.reset(_keys(), init_ids=IDS)
    np.testing.assert_array_equal(again.ro.qpos, st.ro.qpos)          # a function of the keys
    st, *_ = env.step(st, np.zeros((2, 7), np.float32))               # and it steps
    assert np.all(np.isfinite(st.ro.qpos))


# ---- layout -----------------------------------------------------------------------------------------------

def test_layout_shifts_regions_by_the_level_magnitude():
    env = mjx_libero.make(TASK, num_envs=2, perturb="layout=4", settle_steps=0)
    env0 = mjx_libero.make(TASK, num_envs=2)
    st, st0 = env.reset(_keys(), init_ids=IDS), env0.reset(_keys(), init_ids=IDS)
    idx = env.index
    names = idx.object_names
    xy = lambda q, n: q[:, idx.object_qpos[names.index(n)]:][:, :2]   # noqa: E731
    d = {n: xy(st.ro.qpos, n) - xy(st0.ro.qpos, n) for n in names}
    for n in ("plate_1", "cookies_1", "glazed_rim_porcelain_ramekin_1"):       # placed in table regions
        np.testing.assert_allclose(np.linalg.norm(d[n], axis=1), 0.037, atol=1e-9)
    np.testing.assert_allclose(d["akita_black_bowl_1"], d["cookies_1"], atol=1e-12)   # stacked: follows
    np.testing.assert_array_equal(d["akita_black_bowl_2"], 0.0)                        # on a fixture: stays
    assert not np.allclose(d["plate_1"], d["cookies_1"])                               # regions independent
    assert st.pert["layout_shift"].shape == (2, 3, 2)


# ---- language ---------------------------------------------------------------------------------------------

def test_language_levels_rewrite_the_instruction():
    task = mjx_libero.get_task(TASK)
    direct = task.instruction
    seen = set()
    for L in range(1, 6):
        vs = perturb.language_variants(task, L)
        assert vs and all(v.strip() and v != direct for v in vs), L
        seen.update(vs)
    assert perturb.language_variants(task, 3) == [instructions.get(task, "commonsense")]
    assert perturb.language_variants(task, 4) == [instructions.get(task, "indirect")]
    assert "grab the black bowl" not in perturb.language_variants(task, 1)[0]      # 'black' -> 'dark' as well
    env = mjx_libero.make(TASK, num_envs=8, perturb="language=2")
    st = env.reset(_keys(3, 8))
    got = env.instructions(st)
    assert len(got) == 8 and set(got) <= set(perturb.language_variants(task, 2)) and len(set(got)) > 1
    assert env.instruction == perturb.language_variants(task, 2)[0]
    assert env.instruction_for("indirect") == instructions.get(task, "indirect")
    assert mjx_libero.make(TASK).instruction_for() == direct


def test_warp_renderer_refuses_visual_families():
    # checked before the warp renderer is built, so this runs without warp-lang
    with pytest.raises(NotImplementedError, match=r"\['camera', 'background'\].*CPU renderer"):
        mjx_libero.make(TASK, cameras=("agentview",), renderer="warp", perturb="camera=1,background=2,noise=1")
