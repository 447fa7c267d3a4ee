"""Optional robosuite visual meshes (SimConfig(visual='robosuite')): a robosuite-like asset tree is generated
here (small tetrahedra as binary STL), so the test needs neither robosuite nor the network."""

import importlib.util
import os

import jax
import mujoco
import numpy as np
import pytest

from dynin_jax.envs import mjx_libero
from dynin_jax.envs.mjx_libero.scene import robot
from dynin_jax.envs.mjx_libero.scene import SimConfig, build_xml, compile_task
from dynin_jax.envs.mjx_libero.tasks import get_task


def _tetra_stl(path, scale):
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float32) * scale
    faces = [(0, 2, 1), (0, 1, 3), (0, 3, 2), (1, 2, 3)]
    rec = np.zeros(len(faces), dtype=[("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")])
    for i, f in enumerate(faces):
        rec["v"][i] = v[list(f)]
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "wb") as fh:
        fh.write(b"\0" * 80 + np.uint32(len(faces)).tobytes() + rec.tobytes())


@pytest.fixture(scope="module")
def fake_robosuite(tmp_path_factory):
    root = tmp_path_factory.mktemp("robosuite")
    for k, (_, rel, *_r) in enumerate(robot._MESHES):
        _tetra_stl(os.path.join(root, "models", "assets", rel), 0.02 + 0.001 * k)
    return str(root)


def test_meshes_are_visual_only_and_primitives_hide(fake_robosuite):
    task = get_task("libero_spatial/0")
    m, _ = compile_task(task, SimConfig(visual="robosuite", mesh_root=fake_robosuite))
    p, _ = compile_task(task, SimConfig())
    assert m.nmesh == 10 and p.nmesh == 0          # link0-7, hand, finger (shared by both fingers)
    mesh_geoms = [g for g in range(m.ngeom) if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH]
    owners = sorted(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, m.geom_bodyid[g]) for g in mesh_geoms)
    assert owners == sorted([f"link{i}" for i in range(8)] + ["hand", "finger_left", "finger_right"])
    assert all(m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0 and m.geom_group[g] == 1 for g in mesh_geoms)
    for name in ("palm", "finger_left_pad", "finger_right_pad"):   # still colliding, no longer drawn
        g = m.geom(name).id
        assert m.geom_group[g] == robot.HIDDEN_GROUP and m.geom_contype[g] == p.geom_contype[p.geom(name).id]
    np.testing.assert_array_equal(m.body_mass, p.body_mass)
    assert 'file="' + os.path.join(fake_robosuite, "models", "assets") in build_xml(
        task, SimConfig(visual="robosuite", mesh_root=fake_robosuite))


def test_meshes_leave_the_physics_unchanged(fake_robosuite):
    keys = jax.random.split(jax.random.key(0), 2)
    out = []
    for sim in (SimConfig(), SimConfig(visual="robosuite", mesh_root=fake_robosuite)):
        env = mjx_libero.make("libero_spatial/0", num_envs=2, backend="c", sim=sim)
        s = env.reset(keys, init_ids=[0, 1])
        a = np.tile(np.array([0.3, -0.2, -0.5, 0.0, 0.1, 0.0, 1.0], np.float32), (2, 1))
        for _ in range(6):
            s, *_ = env.step(s, a)
        out.append(np.asarray(s.ro.qpos))
    np.testing.assert_allclose(out[0], out[1], atol=1e-10)


def test_missing_robosuite_or_files_are_named(fake_robosuite, tmp_path, monkeypatch):
    task = get_task("libero_spatial/0")
    with pytest.raises(ValueError, match="missing under .*finger_vis.stl"):
        os.makedirs(tmp_path / "models" / "assets", exist_ok=True)
        build_xml(task, SimConfig(visual="robosuite", mesh_root=str(tmp_path)))
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda n, *a: None if n == "robosuite" else real(n, *a))
    with pytest.raises(ValueError, match=r"pip install 'dynin-jax\[meshes\]'"):
        build_xml(task, SimConfig(visual="robosuite"))
    with pytest.raises(ValueError, match="SimConfig.visual must be"):
        build_xml(task, SimConfig(visual="stl"))
