"""Hand-placed success/failure states for every predicate type, checked against numpy re-derivations."""

import mujoco
import numpy as np
import pytest

from dynin_jax.envs import mjx_libero
from dynin_jax.envs.mjx_libero.tasks import predicates
from dynin_jax.envs.mjx_libero.tasks import Pred


@pytest.fixture(scope="module")
def spatial():
    return mjx_libero.make("libero_spatial/4", num_envs=1, backend="c")


@pytest.fixture(scope="module")
def objects():
    return mjx_libero.make("libero_object/0", num_envs=1, backend="c")


def _evaluate(env, preds, qpos):
    """Compile `preds` on a fresh resolver and evaluate them at the (forwarded) qpos; returns (bools, data)."""
    res = predicates.Resolver(env.task, env.model, env.index)
    fns = [predicates.compile_pred(p, res) for p in preds]
    from dynin_jax.envs.mjx_libero.physics.c_backend import CPhysics
    phys = CPhysics(env.model, env.index, env.cfg.sim, np.array(res.pairs).reshape(-1, 2), 1)
    state = phys.init_state(qpos[None])
    ro = phys.readout(state)
    return [bool(f(ro)[0]) for f in fns], phys.datas[0]


def _set_obj(env, q, name, xyz, quat=(1, 0, 0, 0)):
    k = env.index.object_names.index(name)
    a = env.index.object_qpos[k]
    q = q.copy()
    q[a:a + 3], q[a + 3:a + 7] = xyz, quat
    return q


def _body_touch(m, d, body_a, roots_b):
    for c in d.contact[: d.ncon]:
        ba, bb = m.geom_bodyid[c.geom[0]], m.geom_bodyid[c.geom[1]]
        if (ba == body_a and bb in roots_b) or (bb == body_a and ba in roots_b):
            return True
    return False


def test_on_object(spatial):
    env = spatial
    q0 = env.fixed_init_qpos[0].astype(np.float64)
    plate = env.index.object_names.index("plate_1")
    px, py, pz = q0[env.index.object_qpos[plate]:][:3]
    on = Pred("On", ("akita_black_bowl_1", "plate_1"))
    top = pz + 0.016 - 5e-4                     # plate collision top, 0.5 mm of penetration
    ok, _ = _evaluate(env, [on], _set_obj(env, q0, "akita_black_bowl_1", (px + 0.01, py, top)))
    assert ok == [True]
    ok, _ = _evaluate(env, [on], _set_obj(env, q0, "akita_black_bowl_1", (px + 0.04, py, top)))
    assert ok == [False]                         # touching, but 4 cm off centre (> 3 cm)
    ok, _ = _evaluate(env, [on], _set_obj(env, q0, "akita_black_bowl_1", (px, py, top + 0.01)))
    assert ok == [False]                         # centred but hovering: no contact


def test_on_fixture_site_matches_libero_rule(spatial):
    """On(a, site): d = R_site (p - p_site) inside the site box (+10 cm above) and contact with the fixture."""
    env = spatial
    q0 = env.fixed_init_qpos[0].astype(np.float64)
    site = "wooden_cabinet_1_top_side"
    m = env.model
    sid = env.index.site_ids[site]
    d0 = mujoco.MjData(m)
    d0.qpos[:] = q0
    mujoco.mj_forward(m, d0)
    c, r, h = d0.site_xpos[sid].copy(), d0.site_xmat[sid].reshape(3, 3).copy(), m.site_size[sid]
    cab = env.index.body_ids["wooden_cabinet_1"]
    cab_bodies = {b for b in range(m.nbody) if b == cab or m.body_parentid[b] == cab}
    bowl = env.index.body_ids["akita_black_bowl_2"]
    pred = Pred("On", ("akita_black_bowl_2", site))
    rng = np.random.default_rng(0)
    seen = set()
    for dx, dy, dz in np.concatenate([rng.uniform([-0.12, -0.12, -5e-4], [0.12, 0.12, -5e-4], (10, 3)),
                                      [[0.0, 0.0, -5e-4], [0.0, 0.0, 0.03]]]):
        q = _set_obj(env, q0, "akita_black_bowl_2", c + np.array([dx, dy, dz]))
        (got,), data = _evaluate(env, [pred], q)
        off = r @ (data.xpos[bowl] - c)
        want = (h[2] - 0.005 < off[2] < h[2] + 0.10 and abs(off[0]) < h[0] and abs(off[1]) < h[1]
                and _body_touch(m, data, bowl, cab_bodies))
        assert got == want, (dx, dy, dz, off)
        seen.add(got)
    assert seen == {True, False}


def test_on_table_region_has_no_contact_term(spatial):
    env = spatial
    q0 = env.fixed_init_qpos[0].astype(np.float64)
    pred = Pred("On", ("plate_1", "main_table_plate_region"))
    centre = env.task.regions["plate_region"].centre
    ok, _ = _evaluate(env, [pred], _set_obj(env, q0, "plate_1", (*centre, 0.90)))
    assert ok == [True]
    ok, _ = _evaluate(env, [pred], _set_obj(env, q0, "plate_1", (*centre, 0.96)))
    assert ok == [True]                           # 6 cm above the zone: still "On" (LIBERO: +10 cm, no contact)
    ok, _ = _evaluate(env, [pred], _set_obj(env, q0, "plate_1", (centre[0] + 0.02, centre[1], 0.90)))
    assert ok == [False]                          # outside the 2 cm region


def test_in_container_and_drawer(spatial, objects):
    env = objects
    q0 = env.fixed_init_qpos[0].astype(np.float64)
    basket = env.index.object_names.index("basket_1")
    bx, by, bz = q0[env.index.object_qpos[basket]:][:3]
    pred = Pred("In", ("alphabet_soup_1", "basket_1_contain_region"))
    ok, _ = _evaluate(env, [pred], _set_obj(env, q0, "alphabet_soup_1", (bx + 0.03, by - 0.02, bz + 0.011)))
    assert ok == [True]
    ok, _ = _evaluate(env, [pred], _set_obj(env, q0, "alphabet_soup_1", (bx + 0.07, by, bz + 0.011)))
    assert ok == [False]                          # 7 cm off centre: outside the 6.1 cm half-width
    ok, _ = _evaluate(env, [pred], _set_obj(env, q0, "alphabet_soup_1", (bx, by, bz + 0.16)))
    assert ok == [False]                          # above the region
    # the stored state of libero_spatial/4 has bowl_1 in the open top drawer
    ok, _ = _evaluate(spatial, [Pred("In", ("akita_black_bowl_1", "wooden_cabinet_1_top_region"))],
                      spatial.fixed_init_qpos[0].astype(np.float64))
    assert ok == [True]


def test_open_close_turnon_turnoff(spatial):
    env = spatial
    q0 = env.fixed_init_qpos[0].astype(np.float64)
    drawer = env.index.joint_qpos["wooden_cabinet_1_top_level"]
    knob = env.index.joint_qpos["flat_stove_1_button"]
    preds = [Pred("Open", ("wooden_cabinet_1_top_region",)), Pred("Close", ("wooden_cabinet_1_top_region",)),
             Pred("Turnon", ("flat_stove_1",)), Pred("Turnoff", ("flat_stove_1",))]
    q = q0.copy()
    q[drawer], q[knob] = -0.15, 1.0
    ok, _ = _evaluate(env, preds, q)
    assert ok == [True, False, True, False]
    q[drawer], q[knob] = 0.005, -0.003
    ok, _ = _evaluate(env, preds, q)
    assert ok == [False, True, False, True]


def test_unknown_predicate_and_names(spatial):
    res = predicates.Resolver(spatial.task, spatial.model, spatial.index)
    with pytest.raises(ValueError, match="unsupported predicate"):
        predicates.compile_pred(Pred("Stack", ("plate_1", "cookies_1")), res)
    with pytest.raises(ValueError, match="no body of the scene"):
        predicates.compile_pred(Pred("On", ("mug_1", "plate_1")), res)
