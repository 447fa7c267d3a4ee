"""End to end on the tiny config: losses fall, exact resume, damaged checkpoints are rejected,
and one update on 8 fake devices (data x fsdp x tensor) equals the unsharded update."""

import os
import shutil

import jax
import numpy as np
import pytest

from dynin_jax.io.checkpoint import CheckpointError
from dynin_jax.io.metrics import read_metrics
from dynin_jax.train import config as config_lib
from dynin_jax.train import sharding as sh
from dynin_jax.train.loop import MetricsWindow, Trainer, run

from config_test import load_stage1


def tiny_cfg(accum_steps=2, **run_overrides):
    d = load_stage1("tiny")
    d["data"].update(num_episodes=64, batch_size=8)
    d["optim"].update(warmup_steps=5, total_steps=40, accum_steps=accum_steps)
    d["run"].update(max_steps=40, log_every=10, save_every=20, tensorboard=False, progress=False)
    d["mesh"] = {"data": 1, "fsdp": 1, "tensor": 1}  # one device; the 8-device case is its own test
    d["run"].update(run_overrides)
    return config_lib.from_dict(d)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    workdir = str(tmp_path_factory.mktemp("tiny"))
    run(tiny_cfg(accum_steps=1), workdir)
    return workdir


def test_every_objective_loss_falls(trained):
    rows = read_metrics(os.path.join(trained, "metrics.jsonl"))
    first, last = rows[0], rows[-1]
    assert last["step"] == 40
    for obj in ("po", "wm", "gp", "tu"):
        assert last[f"{obj}/loss"] < 0.8 * first[f"{obj}/loss"], (obj, first[f"{obj}/loss"], last[f"{obj}/loss"])
    assert np.isfinite(last["grad_norm"]) and last["tokens_per_s"] > 0


def test_checkpoint_holds_config_space_and_stats(trained):
    t = Trainer(tiny_cfg(accum_steps=1), trained)
    meta = t.ckpt.read_meta(40)
    assert meta["step"] == 40 and meta["micro_step"] == 40
    assert meta["token_space"]["name"] == "tiny"
    stats = meta["action_stats"]["synthetic_reach"]
    assert len(stats["low"]) == 7 and stats["gripper_dims"] == [6]
    assert sorted(t.ckpt.all_steps()) == [20, 40]


def test_resume_gives_the_same_next_step(tmp_path):
    """Stop after the step-4 save (as a kill would), resume, compare with an uninterrupted run."""
    full, split = str(tmp_path / "full"), str(tmp_path / "split")
    run(tiny_cfg(max_steps=6, save_every=2, log_every=1), full)
    run(tiny_cfg(max_steps=4, save_every=2, log_every=1), split)
    run(tiny_cfg(max_steps=6, save_every=2, log_every=1), split)
    a = {r["step"]: r for r in read_metrics(os.path.join(full, "metrics.jsonl"))}
    b = {r["step"]: r for r in read_metrics(os.path.join(split, "metrics.jsonl"))}
    for step in (5, 6):
        keys = [k for k in a[step] if k.endswith("/loss") or k == "grad_norm"]
        assert set(keys) == {k for k in b[step] if k.endswith("/loss") or k == "grad_norm"}
        assert "po/loss" in keys
        for k in keys:
            assert a[step][k] == pytest.approx(b[step][k], rel=1e-6, abs=1e-7), (step, k)
    ta, tb = Trainer(tiny_cfg(), full), Trainer(tiny_cfg(), split)
    pa, _, _ = ta.ckpt.restore(6, ta.abstract_params_sharded)
    pb, _, _ = tb.ckpt.restore(6, tb.abstract_params_sharded)
    for x, y in zip(jax.tree.leaves(pa), jax.tree.leaves(pb)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6, atol=1e-7)


def test_partial_and_corrupt_checkpoints_are_rejected(trained, tmp_path):
    work = str(tmp_path / "copy")
    shutil.copytree(trained, work)
    ckdir = os.path.join(work, "checkpoints")
    # a step whose save never finished: an item is missing
    shutil.rmtree(os.path.join(ckdir, "40", "opt_state"))
    t = Trainer(tiny_cfg(accum_steps=1), work)
    with pytest.raises(CheckpointError, match=r"checkpoints/40 is incomplete: missing \['opt_state'\]"):
        t.restore_or_init()
    # a step whose array data is damaged
    shutil.rmtree(os.path.join(ckdir, "40"))
    for root, _, files in os.walk(os.path.join(ckdir, "20", "params")):
        for f in files:
            p = os.path.join(root, f)
            if os.path.getsize(p) > 64:
                with open(p, "r+b") as fh:
                    fh.truncate(16)
    with pytest.raises(CheckpointError, match="checkpoints/20"):
        Trainer(tiny_cfg(accum_steps=1), work).restore_or_init()


def test_weights_only_load_resets_optimizer(trained, tmp_path):
    cfg = tiny_cfg(init_weights_from=os.path.join(trained, "checkpoints"))
    t = Trainer(cfg, str(tmp_path / "seg2"))
    state = t.restore_or_init()
    src = Trainer(tiny_cfg(accum_steps=1), trained)
    p40, _, _ = src.ckpt.restore(40, src.abstract_params_sharded)
    for x, y in zip(jax.tree.leaves(state.params), jax.tree.leaves(p40)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert state.step == 0
    assert all(float(np.abs(np.asarray(x)).max()) == 0 for x in jax.tree.leaves(state.opt_state)
               if np.asarray(x).ndim > 0)


def test_sharded_update_equals_unsharded(tmp_path):
    assert jax.device_count() == 8, "conftest sets 8 fake CPU devices"
    cfg = tiny_cfg(max_steps=1)
    one = Trainer(cfg, str(tmp_path / "one"))
    assert one.mesh.devices.size == 1
    eight = Trainer(cfg, str(tmp_path / "eight"), mesh=sh.make_mesh(config_lib.MeshSection(2, 2, 2)))
    s1 = one.init_state(jax.random.key(0))
    s8 = eight.init_state(jax.random.key(0))
    q = jax.tree.leaves(s8.params["blocks"]["q_proj"]["kernel"])[0]
    assert q.sharding.spec == jax.sharding.PartitionSpec(None, "fsdp", "tensor")
    s1, m1 = one.train_step(s1)
    s8, m8 = eight.train_step(s8)
    w1, w8 = MetricsWindow(), MetricsWindow()
    w1.add(m1)
    w8.add(m8)
    m1, m8 = w1.mean(), w8.mean()
    assert set(m1) == set(m8) and "po/loss" in m1
    for k in m1:
        np.testing.assert_allclose(m1[k], m8[k], rtol=2e-4, atol=1e-6, err_msg=k)
    for x, y in zip(jax.tree.leaves(s1.params), jax.tree.leaves(s8.params)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-3, atol=1e-6)


def test_metrics_window_mixture_loss_hand_computed():
    from dynin_jax.objectives import Objective as O
    w = MetricsWindow({O.PO: 1.0, O.WM: 0.2, O.GP: 0.2, O.TU: 0.05}, beta=0.2)
    w.add({"po/mdm": [2.0], "_micro_steps": [[(O.PO, 2.0, 0.5), (O.WM, 1.0, None)], [(O.GP, 3.0, None)]]})
    w.add({"po/mdm": [4.0], "_micro_steps": [[(O.TU, 2.0, None)]]})
    out = w.mean()
    # micro-steps: (1*(2 + 0.2*0.5) + 0.2*1)/2 = 1.15 ; 0.2*3 = 0.6 ; 0.05*2 = 0.1
    assert out["loss"] == pytest.approx((1.15 + 0.6 + 0.1) / 3)
    assert out["po/mdm"] == pytest.approx(3.0) and w.steps == 0
