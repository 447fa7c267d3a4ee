"""C-backend env: resets from keys, batch == singles, controller tracking, input errors."""

import jax
import numpy as np
import pytest

from dynin_jax.envs import mjx_libero
from dynin_jax.envs.mjx_libero import xp as xpl
from dynin_jax.envs.mjx_libero.physics import controller

TASK = "libero_spatial/0"


@pytest.fixture(scope="module")
def env4():
    return mjx_libero.make(TASK, num_envs=4, backend="c")


@pytest.fixture(scope="module")
def env1():
    return mjx_libero.make(TASK, num_envs=1, backend="c")


def _keys(seed, n):
    return jax.random.split(jax.random.key(seed), n)


def test_fixed_reset_is_a_function_of_the_keys(env4):
    a = env4.reset(_keys(0, 4))
    b = env4.reset(_keys(0, 4))
    np.testing.assert_array_equal(a.ro.qpos, b.ro.qpos)
    np.testing.assert_array_equal(a.init_id, b.init_id)
    c = env4.reset(_keys(1, 4))
    assert not np.array_equal(a.init_id, c.init_id)
    s = env4.reset(_keys(0, 4), init_ids=[3, 1, 4, 1])
    np.testing.assert_array_equal(s.init_id, [3, 1, 4, 1])
    np.testing.assert_allclose(s.ro.qpos, env4.fixed_init_qpos[[3, 1, 4, 1]].astype(np.float64), atol=1e-7)
    assert not s.done.any() and not s.success.any() and (s.t == 0).all()


def test_random_layouts_are_reproducible():
    env = mjx_libero.make(TASK, num_envs=2, backend="c", init="random", settle_steps=2)
    a, b = env.reset(_keys(7, 2)), env.reset(_keys(7, 2))
    np.testing.assert_array_equal(a.ro.qpos, b.ro.qpos)
    c = env.reset(_keys(8, 2))
    assert np.abs(a.ro.qpos - c.ro.qpos).max() > 1e-3
    # objects land inside their BDDL regions (plate region is 2 cm wide, 1 mm drop + settling)
    k = env.index.object_names.index("plate_1")
    xy = a.ro.qpos[:, env.index.object_qpos[k]:][:, :2]
    assert np.all(np.abs(xy - np.array(env.task.regions["plate_region"].centre)) < 0.0101)


def test_batch_of_four_equals_four_single_runs(env4, env1):
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (6, 4, 7)).astype(np.float32)
    ids = [0, 5, 9, 2]
    s4 = env4.reset(_keys(0, 4), init_ids=ids)
    for a in actions:
        s4, obs4, r4, d4, _ = env4.step(s4, a)
    for i, init_id in enumerate(ids):
        s1 = env1.reset(_keys(0, 1), init_ids=[init_id])
        for a in actions:
            s1, obs1, *_ = env1.step(s1, a[i:i + 1])
        np.testing.assert_allclose(s1.ro.qpos[0], s4.ro.qpos[i], atol=1e-10)
        np.testing.assert_allclose(obs1["state"][0], obs4["state"][i], atol=1e-6)


def test_controller_tracks_targets(env1):
    """Closed loop on LIBERO deltas (a = clip(err / 5 cm)) reaches position and yaw targets."""
    s = env1.reset(_keys(0, 1), init_ids=[0])
    eef = env1.index.eef_site
    p0 = s.ro.site_xpos[0, eef].copy()
    r0 = s.ro.site_xmat[0, eef].copy()
    r_goal = xpl.axis_angle_to_mat(np, np.array([0.0, 0.0, 0.4])) @ r0
    worst = 0.0
    for waypoint in (np.array([0.08, 0.0, -0.05]), np.array([0.08, 0.1, -0.05]), np.array([0.0, 0.1, 0.05])):
        target = p0 + waypoint
        for _ in range(25):
            err = target - s.ro.site_xpos[0, eef]
            rot_err = xpl.rotation_error(np, r_goal, s.ro.site_xmat[0, eef])
            a = np.concatenate([np.clip(err / 0.05, -1, 1), np.clip(rot_err / 0.5, -1, 1), [-1.0]])[None]
            s, *_ = env1.step(s, a.astype(np.float32))
        worst = max(worst, float(np.linalg.norm(target - s.ro.site_xpos[0, eef])))
        ang = np.linalg.norm(xpl.rotation_error(np, r_goal, s.ro.site_xmat[0, eef]))
        assert ang < 0.03, ang
    assert worst < 0.005, worst


def test_single_delta_moves_along_the_command(env1):
    s = env1.reset(_keys(0, 1), init_ids=[1])
    eef = env1.index.eef_site
    p0 = s.ro.site_xpos[0, eef].copy()
    a = np.array([[0.0, 1.0, 0.0, 0.0, 0.0, 0.0, -1.0]], np.float32)
    s, *_ = env1.step(s, a)
    s, *_ = env1.step(s, np.zeros((1, 7), np.float32))
    dp = s.ro.site_xpos[0, eef] - p0
    assert 0.01 < dp[1] < 0.05 and abs(dp[0]) < 0.004 and abs(dp[2]) < 0.004, dp


def test_gripper_closes_and_opens(env1):
    s = env1.reset(_keys(0, 1), init_ids=[0])
    close = np.array([[0, 0, 0, 0, 0, 0, 1.0]], np.float32)
    for _ in range(3):
        s, obs, *_ = env1.step(s, close)
    assert s.grip[0] == pytest.approx(-0.25)        # robosuite ramp: 0.01 per substep = 0.25 per action
    for _ in range(5):
        s, obs, *_ = env1.step(s, close)
    assert s.grip[0] == 1.0
    for _ in range(4):                             # the finger servos lag the command (joint damping 100)
        s, obs, *_ = env1.step(s, close)
    assert s.grip[0] == 1.0 and np.all(np.abs(obs["robot0_gripper_qpos"][0]) < 0.004)
    for _ in range(12):
        s, obs, *_ = env1.step(s, -close)
    assert s.grip[0] == -1.0 and obs["robot0_gripper_qpos"][0][0] > 0.035


def test_osc_matches_numpy_reference():
    """osc_torques vs a loop-based re-derivation of robosuite's OSC (pinv, decoupled pos/ori, null space)."""
    rng = np.random.default_rng(3)
    a = rng.normal(size=(7, 7))
    mass = a @ a.T + 7 * np.eye(7)
    jp, jr = rng.normal(size=(3, 7)), rng.normal(size=(3, 7))
    bias, q, qd, qn = rng.normal(size=7), rng.normal(size=7), rng.normal(size=7) * 0.1, rng.normal(size=7)
    pos, goal = rng.normal(size=3), rng.normal(size=3) * 0.01
    rot = xpl.axis_angle_to_mat(np, rng.normal(size=3))
    grot = xpl.axis_angle_to_mat(np, rng.normal(size=3) * 0.1) @ rot
    cfg = controller.OSCConfig()
    got = controller.osc_torques(jp, jr, mass, bias, q, qd, pos, rot, pos + goal, grot, qn, cfg)
    minv = np.linalg.inv(mass)
    j = np.vstack([jp, jr])
    lam_p, lam_r = np.linalg.pinv(jp @ minv @ jp.T), np.linalg.pinv(jr @ minv @ jr.T)
    lam = np.linalg.pinv(j @ minv @ j.T)
    kp, kd = 150.0, 2 * np.sqrt(150.0)
    e_o = 0.5 * sum(np.cross(rot[:, i], grot[:, i]) for i in range(3))
    f = lam_p @ (kp * goal - kd * (jp @ qd))
    t = lam_r @ (kp * e_o - kd * (jr @ qd))
    tau = j.T @ np.concatenate([f, t])
    null = np.eye(7) - j.T @ (minv @ j.T @ lam).T
    tau += null @ (mass @ (10 * (qn - q) - 2 * np.sqrt(10) * qd)) + bias
    tau = np.clip(tau, -controller.TORQUE_LIMIT, controller.TORQUE_LIMIT)
    np.testing.assert_allclose(got, tau, rtol=2e-3, atol=1e-3)   # the controller adds a 1e-6 ridge to Lambda^-1


def test_bad_inputs_give_clear_errors(env1):
    s = env1.reset(_keys(0, 1))
    with pytest.raises(ValueError, match=r"actions must be float32\[1, 7\].*got shape \(1, 6\)"):
        env1.step(s, np.zeros((1, 6), np.float32))
    with pytest.raises(ValueError, match=r"got shape \(7,\)"):
        env1.step(s, np.zeros((7,), np.float32))
    bad = np.zeros((1, 7), np.float32)
    bad[0, 3] = np.nan
    with pytest.raises(ValueError, match=r"NaN/inf at \[env, dim\]=\[0, 3\]"):
        env1.step(s, bad)
    with pytest.raises(ValueError, match="outside what the renderer can make"):
        mjx_libero.make(TASK, cameras=("agentview",), image_size=1024)
    with pytest.raises(ValueError, match="image_size must be"):
        mjx_libero.make(TASK, cameras=("agentview",), image_size=128.5)
    with pytest.raises(ValueError, match="unknown camera"):
        mjx_libero.make(TASK, cameras=("frontview",))
    with pytest.raises(ValueError, match="backend must be one of"):
        mjx_libero.make(TASK, backend="gpu")
    with pytest.raises(ValueError, match="unknown make\\(\\) options"):
        mjx_libero.make(TASK, num_env=2)
    with pytest.raises(ValueError, match="init_ids must be 1 ints"):
        env1.reset(_keys(0, 1), init_ids=[50])
    with pytest.raises(ValueError, match="reset got 3 keys"):
        env1.reset(_keys(0, 3))
