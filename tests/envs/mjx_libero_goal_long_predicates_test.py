"""Goal/Long predicates on hand-placed states: microwave Open/Close, drawer Close + In, stove Turnon/Turnoff,
the tilted rack site (LIBERO's R_site quirk), the rotated caddy compartment, living-room table regions."""

import mujoco
import numpy as np
import pytest

from dynin_jax.envs import mjx_libero
from dynin_jax.envs.mjx_libero.tasks import predicates
from dynin_jax.envs.mjx_libero.physics.c_backend import CPhysics
from dynin_jax.envs.mjx_libero.tasks import Pred


def _env(name):
    return mjx_libero.make(name, num_envs=1, backend="c")


def _evaluate(env, preds, qpos):
    res = predicates.Resolver(env.task, env.model, env.index)
    fns = [predicates.compile_pred(p, res) for p in preds]
    phys = CPhysics(env.model, env.index, env.cfg.sim, np.array(res.pairs).reshape(-1, 2), 1)
    ro = phys.readout(phys.init_state(qpos[None]))
    return [bool(f(ro)[0]) for f in fns], phys.datas[0]


def _set(env, q, name, xyz, quat=(1, 0, 0, 0)):
    a = env.index.object_qpos[env.index.object_names.index(name)]
    q = q.copy()
    q[a:a + 3], q[a + 3:a + 7] = xyz, quat
    return q


def _forward(env, q):
    d = mujoco.MjData(env.model)
    d.qpos[:] = q
    mujoco.mj_forward(env.model, d)
    return d


def test_microwave_open_close_thresholds():
    env = _env("libero_10/9")
    q0 = env.fixed_init_qpos[0].astype(np.float64)
    door = env.index.joint_qpos["microwave_1_microjoint"]
    preds = [Pred("Open", ("microwave_1",)), Pred("Close", ("microwave_1",))]
    # LIBERO: open if qpos < -1.3, closed if qpos > -0.005 (section 5)
    for v, want in ((-1.5, [True, False]), (-1.29, [False, False]), (-0.006, [False, False]),
                    (-0.004, [False, True]), (0.0, [False, True])):
        q = q0.copy()
        q[door] = v
        assert _evaluate(env, preds, q)[0] == want, v
    assert q0[door] < -1.3                              # stored states start open


def test_mug_in_microwave_heating_region():
    env = _env("libero_10/9")
    q0 = env.fixed_init_qpos[0].astype(np.float64)
    d = _forward(env, q0)
    sid = env.index.site_ids["microwave_1_heating_region"]
    c, h = d.site_xpos[sid].copy(), env.model.site_size[sid]
    ext = np.abs(d.site_xmat[sid].reshape(3, 3) @ h)
    pred = [Pred("In", ("white_yellow_mug_1", "microwave_1_heating_region"))]
    floor = c[2] - ext[2] - 0.01                       # LIBERO widens the lower z bound by 1 cm
    for off, want in (((0.0, 0.0, -ext[2] + 0.01), True), ((0.0, 0.0, floor - c[2] + 0.002), True),
                      ((0.0, 0.0, floor - c[2] - 0.002), False), ((ext[0] + 0.01, 0.0, 0.0), False),
                      ((0.0, -ext[1] - 0.005, 0.0), False)):
        q = _set(env, q0, "white_yellow_mug_1", c + np.array(off))
        assert _evaluate(env, pred, q)[0] == [want], off


def test_drawer_close_and_in_bottom_region():
    env = _env("libero_10/3")
    q0 = env.fixed_init_qpos[0].astype(np.float64)
    j = env.index.joint_qpos["white_cabinet_1_bottom_level"]
    preds = [Pred("Close", ("white_cabinet_1_bottom_region",)), Pred("Open", ("white_cabinet_1_bottom_region",)),
             Pred("In", ("akita_black_bowl_1", "white_cabinet_1_bottom_region"))]
    assert -0.16 <= q0[j] <= -0.14
    q = q0.copy()
    q[j] = 0.003
    d = _forward(env, q)
    site = d.site_xpos[env.index.site_ids["white_cabinet_1_bottom_region"]].copy()
    q = _set(env, q, "akita_black_bowl_1", site + np.array([0.0, 0.0, -0.025]))
    assert _evaluate(env, preds, q)[0] == [True, False, True]
    q[j] = -0.001                                      # Close needs qpos > 0 (fully shut); the bowl stays inside
    assert _evaluate(env, preds, q)[0] == [False, False, True]
    q[j] = -0.15
    assert _evaluate(env, preds, q)[0] == [False, True, False]    # drawer out by 15 cm, the bowl left behind


def test_stove_turn_on_off():
    env = _env("libero_10/8")
    q0 = env.fixed_init_qpos[0].astype(np.float64)
    k = env.index.joint_qpos["flat_stove_1_button"]
    assert q0[k] >= 0.5                                # KITCHEN_SCENE8 starts with the stove on
    preds = [Pred("Turnon", ("flat_stove_1",)), Pred("Turnoff", ("flat_stove_1",))]
    for v, want in ((0.5, [True, False]), (0.49, [False, False]), (-0.001, [False, True]), (1.9, [True, False])):
        q = q0.copy()
        q[k] = v
        assert _evaluate(env, preds, q)[0] == want, v


def test_bottle_on_tilted_rack_site_follows_libero_rule():
    """d = R_site (p - p_site) (R, not R^T), box test, plus contact with the rack; against a numpy re-derivation."""
    env = _env("libero_goal/9")
    q0 = env.fixed_init_qpos[0].astype(np.float64)
    m = env.model
    sid = env.index.site_ids["wine_rack_1_top_region"]
    d0 = _forward(env, q0)
    c, r, h = d0.site_xpos[sid].copy(), d0.site_xmat[sid].reshape(3, 3).copy(), m.site_size[sid]
    rack = env.index.body_ids["wine_rack_1"]
    bottle = env.index.body_ids["wine_bottle_1"]
    rack_rot = d0.xmat[rack].reshape(3, 3)
    cup = d0.xpos[rack] + rack_rot @ np.array([0.0, -0.036, 0.24])      # the holder's floor (objects.RACK_CUP)
    pred = Pred("On", ("wine_bottle_1", "wine_rack_1_top_region"))
    seen = set()
    for dz in (-0.0005, 0.02, 0.2):
        for dy in (0.0, 0.03, -0.06):
            q = _set(env, q0, "wine_bottle_1", cup + np.array([0.0, dy, dz]))
            (got,), data = _evaluate(env, [pred], q)
            off = r @ (data.xpos[bottle] - c)
            touch = any({m.geom_bodyid[g] for g in con.geom} == {bottle, rack} for con in data.contact[:data.ncon])
            want = (h[2] - 0.005 < off[2] < h[2] + 0.10 and abs(off[0]) < h[0] and abs(off[1]) < h[1] and touch)
            assert got == want, (dy, dz, off, touch)
            seen.add(got)
    assert seen == {True, False}


def test_book_in_rotated_caddy_compartment():
    env = _env("libero_10/5")
    q0 = env.fixed_init_qpos[0].astype(np.float64)
    d = _forward(env, q0)
    sid = env.index.site_ids["desk_caddy_1_back_contain_region"]
    c = d.site_xpos[sid].copy()
    ext = np.abs(d.site_xmat[sid].reshape(3, 3) @ env.model.site_size[sid])
    assert ext == pytest.approx([0.0278, 0.0622, 0.0605], abs=1e-4)   # quat (0, 0, 1, 0): a half turn about z
    pred = [Pred("In", ("black_book_1", "desk_caddy_1_back_contain_region"))]
    yaw90 = (np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4))
    base = c - np.array([0.0, 0.0, ext[2] - 0.005])
    assert _evaluate(env, pred, _set(env, q0, "black_book_1", base, yaw90))[0] == [True]
    assert _evaluate(env, pred, _set(env, q0, "black_book_1", base + [ext[0] + 0.004, 0, 0], yaw90))[0] == [False]
    front = d.site_xpos[env.index.site_ids["desk_caddy_1_front_contain_region"]]
    assert _evaluate(env, pred, _set(env, q0, "black_book_1", np.r_[front[:2], base[2]], yaw90))[0] == [False]


def test_living_room_table_region_and_mug_on_plate():
    env = _env("libero_10/6")
    q0 = env.fixed_init_qpos[0].astype(np.float64)
    reg = env.task.regions["plate_right_region"]
    z = 0.437
    pudding = [Pred("On", ("chocolate_pudding_1", "living_room_table_plate_right_region"))]
    assert _evaluate(env, pudding, _set(env, q0, "chocolate_pudding_1", (*reg.centre, z)))[0] == [True]
    assert _evaluate(env, pudding, _set(env, q0, "chocolate_pudding_1", (reg.x1 + 0.01, reg.centre[1], z)))[0] == [False]
    plate = env.index.object_qpos[env.index.object_names.index("plate_1")]
    px, py, pz = q0[plate:plate + 3]
    mug = [Pred("On", ("porcelain_mug_1", "plate_1"))]
    top = pz + 0.016 - 5e-4
    assert _evaluate(env, mug, _set(env, q0, "porcelain_mug_1", (px + 0.02, py, top)))[0] == [True]
    assert _evaluate(env, mug, _set(env, q0, "porcelain_mug_1", (px + 0.035, py, top)))[0] == [False]
    assert _evaluate(env, mug, _set(env, q0, "porcelain_mug_1", (px, py, top + 0.01)))[0] == [False]
