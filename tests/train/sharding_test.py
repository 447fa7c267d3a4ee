"""Partition rules, abstract (allocation-free) init of 8b, re-sharding on restore, optimizer-state offload."""

import jax
import numpy as np
import pytest

from dynin_jax import model as model_lib
from dynin_jax.train import config as config_lib
from dynin_jax.train import sharding as sh
from dynin_jax.train.loop import MetricsWindow, Trainer

from config_test import load_stage1

RULE_NAMES = {name for name, _ in sh.PARAM_RULES}


def _axes_leaves(tree):
    return jax.tree.leaves(tree, is_leaf=lambda t: isinstance(t, tuple))


@pytest.mark.parametrize("preset", model_lib.PRESETS)
def test_partition_rules_cover_every_parameter(preset):
    cfg = model_lib.ModelConfig.preset(preset, 139520)
    _, abstract = model_lib.abstract_params(cfg)
    axes = model_lib.param_logical_axes(abstract)
    paths = jax.tree_util.tree_leaves_with_path(abstract)
    leaves = _axes_leaves(axes)
    assert len(paths) == len(leaves) == 12
    for (path, x), ax in zip(paths, leaves):
        assert len(ax) == x.ndim, jax.tree_util.keystr(path)
        unmatched = [a for a in ax if a is not None and a not in RULE_NAMES]
        assert not unmatched, f"{jax.tree_util.keystr(path)}: logical axes {unmatched} have no rule"


def test_8b_abstract_init_compiles_sharded_without_allocating():
    """FSDP over 8 fake devices: the init program's outputs are 1/8 of the model per device."""
    mesh = sh.make_mesh(config_lib.MeshSection(data=1, fsdp=8, tensor=1))
    cfg = model_lib.ModelConfig.preset("8b", 139520)
    _, abstract = model_lib.abstract_params(cfg)
    shardings = sh.param_shardings(mesh, abstract, model_lib.param_logical_axes(abstract))
    init = jax.jit(lambda k: model_lib.init(cfg, k)[1], out_shardings=shardings)
    compiled = init.lower(jax.random.key(0)).compile()
    total = model_lib.count_params(abstract) * 4
    out_bytes = compiled.memory_analysis().output_size_in_bytes
    assert total / 8 * 0.99 < out_bytes < total / 8 * 1.01, (out_bytes, total)


def tiny_trainer(tmp_path, name, mesh_sizes, **optim):
    d = load_stage1("tiny")
    d["data"].update(num_episodes=16, batch_size=8)
    d["optim"].update(accum_steps=1, **optim)
    d["run"].update(max_steps=1, tensorboard=False, progress=False)
    mesh = sh.make_mesh(config_lib.MeshSection(*mesh_sizes),
                        jax.devices()[:int(np.prod(mesh_sizes))])
    return Trainer(config_lib.from_dict(d), str(tmp_path / name), mesh=mesh)


def test_restore_onto_a_different_mesh_shape(tmp_path):
    a = tiny_trainer(tmp_path, "a", (2, 2, 2))
    state = a.init_state(jax.random.key(3))
    a.save(state)
    a.ckpt.wait()
    b = tiny_trainer(tmp_path, "a", (1, 4, 1))
    params, opt_state, meta = b.ckpt.restore(0, b.abstract_params_sharded, b.abstract_opt)
    assert meta["step"] == 0
    q = jax.tree.leaves(params["blocks"]["q_proj"]["kernel"])[0]
    assert dict(q.sharding.mesh.shape) == {"data": 1, "fsdp": 4, "tensor": 1}
    for x, y in zip(jax.tree.leaves(state.params), jax.tree.leaves(params)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    for x, y in zip(jax.tree.leaves(state.opt_state), jax.tree.leaves(opt_state)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_offloaded_optimizer_state_gives_the_same_update(tmp_path):
    plain = tiny_trainer(tmp_path, "plain", (1, 1, 1))
    off = tiny_trainer(tmp_path, "off", (1, 1, 1), offload_opt_state=True)
    s0, s1 = plain.init_state(jax.random.key(0)), off.init_state(jax.random.key(0))
    mu = [x for x in jax.tree.leaves(s1.opt_state) if getattr(x, "ndim", 0) >= 2][0]
    assert mu.sharding.memory_kind == "pinned_host"
    s0, m0 = plain.train_step(s0)
    s1, m1 = off.train_step(s1)
    w0, w1 = MetricsWindow(), MetricsWindow()
    w0.add(m0)
    w1.add(m1)
    assert w0.mean() == pytest.approx(w1.mean(), rel=1e-6)
    for x, y in zip(jax.tree.leaves(s0.params), jax.tree.leaves(s1.params)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6, atol=1e-7)
    assert [x for x in jax.tree.leaves(s1.opt_state) if getattr(x, "ndim", 0) >= 2][0].sharding.memory_kind == "pinned_host"
