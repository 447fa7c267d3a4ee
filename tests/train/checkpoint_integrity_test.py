"""Checkpoint integrity, tested as the faults: a flipped byte in a params and in an opt-state file, a
deleted and a truncated data file, a damaged checksums.json, an incomplete latest step with an earlier
good one (the latest_valid fallback), and the weights readers (weights-only load, Policy.load). Each
fault is injected into a copy of a tiny checkpoint."""

import json
import logging
import os
import shutil

import jax
import numpy as np
import orbax.checkpoint as ocp
import pytest

from dynin_jax.inference.policy import Policy
from dynin_jax.io import checksums
from dynin_jax.io.checkpoint import Checkpointer, CorruptCheckpointError, policy_meta
from dynin_jax.tokenizers.action import ActionStats
from dynin_jax.train.loop import Trainer

from train_test import tiny_cfg

STATS = {"synthetic_reach": ActionStats(low=(-1.0,) * 7, high=(1.0,) * 7)}


def _host(tree):
    return {checksums.tree_key(p): np.asarray(x) for p, x in jax.tree_util.tree_flatten_with_path(tree)[0]}


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    """A workdir with steps 10 and 20 (different weights) and the saved values, as numpy."""
    work = str(tmp_path_factory.mktemp("integrity"))
    t = Trainer(tiny_cfg(accum_steps=1), work)
    saved = {}
    for step, seed in ((10, 1), (20, 2)):
        s = t.init_state(jax.random.key(seed))
        s.step = step
        rng = np.random.default_rng(seed)  # moments as after some updates (fresh ones are all zero)
        s.opt_state = jax.tree.map(lambda x: jax.device_put(rng.normal(size=x.shape).astype(x.dtype), x.sharding)
                                   if jax.numpy.issubdtype(x.dtype, jax.numpy.floating) else x, s.opt_state)
        t.ckpt.save(step, s.params, s.opt_state, policy_meta(t.cfg, STATS, step=step, micro_step=step))
        saved[step] = (_host(s.params), _host(s.opt_state))
    t.ckpt.close()
    return work, saved


@pytest.fixture
def work(pristine, tmp_path):
    d = str(tmp_path / "work")
    shutil.copytree(pristine[0], d)
    return d


def _trainer(work, **run):
    return Trainer(tiny_cfg(accum_steps=1, **run), work)




def _changed_arrays(original: dict, item_dir: str, prefix: str) -> set[str]:
    """Arrays whose stored values differ, found by restoring the damaged item with plain Orbax (no
    checksums involved) and comparing with the values that were saved."""
    got = _host(ocp.PyTreeCheckpointer().restore(item_dir))
    return {f"{prefix}/{k}" for k in original if not np.array_equal(original[k], got[k])}


def test_flipped_params_byte_names_step_file_and_array(pristine, work, faults):
    ckdir = os.path.join(work, "checkpoints")
    victim = faults.largest_data_file(os.path.join(ckdir, "20", "params"))
    faults.flip(victim)
    rel = os.path.relpath(victim, os.path.join(ckdir, "20"))
    changed = _changed_arrays(pristine[1][20][0], os.path.join(ckdir, "20", "params"), "params")
    assert changed, "the flip must change stored values for this test to mean anything"
    t = _trainer(work)
    with pytest.raises(CorruptCheckpointError) as e:
        t.ckpt.restore(20, t.abstract_params_sharded)
    msg = str(e.value)
    assert "checkpoints/20 (step 20) is damaged" in msg and f"file {rel} changed since it was saved" in msg
    named = {line.split()[2].rstrip(":") for line in msg.splitlines() if line.startswith("  - array ")}
    assert named == changed, msg
    # a resume refuses it too and points at the fallback; nothing is moved or trusted
    with pytest.raises(CorruptCheckpointError, match=r"run.resume_from=latest_valid .*earlier steps: \[10\]\)"):
        t.restore_or_init()
    assert sorted(os.listdir(ckdir)) == ["10", "20"]


def test_flipped_opt_state_byte_is_caught_at_resume_not_one_step_later(pristine, work, faults):
    ckdir = os.path.join(work, "checkpoints")
    victim = faults.largest_data_file(os.path.join(ckdir, "20", "opt_state"))
    faults.flip(victim)
    rel = os.path.relpath(victim, os.path.join(ckdir, "20"))
    changed = _changed_arrays(pristine[1][20][1], os.path.join(ckdir, "20", "opt_state"), "opt_state")
    assert changed
    with pytest.raises(CorruptCheckpointError) as e:
        _trainer(work).restore_or_init()
    msg = str(e.value)
    assert f"file {rel} changed" in msg and all(f"array {a}:" in msg for a in changed), msg
    # the weights alone (a weights-only load) do not read opt_state: they still restore, verified
    t = _trainer(work)
    params, _, _ = t.ckpt.restore(20, t.abstract_params_sharded)
    assert all(np.array_equal(v, pristine[1][20][0][k]) for k, v in _host(params).items())


def test_deleted_data_file_gives_one_message_without_orbax_noise(work, monkeypatch, capfd, caplog, faults):
    ckdir = os.path.join(work, "checkpoints")
    victim = faults.largest_data_file(os.path.join(ckdir, "20", "params"))
    size = os.path.getsize(victim)
    os.remove(victim)
    rel = os.path.relpath(victim, os.path.join(ckdir, "20"))

    def no_orbax(*a, **k):
        raise AssertionError("Orbax must not be asked to restore a step with missing files")

    t = _trainer(work)
    monkeypatch.setattr(ocp.CheckpointManager, "restore", no_orbax)
    capfd.readouterr()
    caplog.clear()
    with caplog.at_level(logging.WARNING), pytest.raises(CorruptCheckpointError) as e:
        t.ckpt.restore(20, t.abstract_params_sharded)
    assert f"file {rel} is missing (saved with {size} bytes)" in str(e.value)
    assert "  - array params/" in str(e.value)  # the arrays that cannot be read are named
    out, err = capfd.readouterr()
    assert "Traceback" not in out + err and not [r for r in caplog.records if r.levelno >= logging.WARNING]


def test_truncated_file_and_damaged_checksums_are_named(work, faults):
    ckdir = os.path.join(work, "checkpoints")
    victim = faults.largest_data_file(os.path.join(ckdir, "10", "params"))
    size = os.path.getsize(victim)
    with open(victim, "r+b") as f:
        f.truncate(size // 2)
    rel = os.path.relpath(victim, os.path.join(ckdir, "10"))
    t = _trainer(work)
    with pytest.raises(CorruptCheckpointError, match=f"file {rel} has {size // 2} bytes, saved with {size}"):
        t.ckpt.restore(10, t.abstract_params_sharded)
    sums = os.path.join(ckdir, "20", checksums.FILENAME)
    text = open(sums).read()
    open(sums, "w").write(text.replace('"crc32c": "', '"crc32c": "0', 1))
    with pytest.raises(CorruptCheckpointError, match=r"checkpoints/20 \(step 20\): .*checksums.json is damaged"):
        t.ckpt.restore(20, t.abstract_params_sharded)


def test_incomplete_latest_step_falls_back_to_the_newest_verified_step(pristine, work, caplog):
    ckdir = os.path.join(work, "checkpoints")
    shutil.rmtree(os.path.join(ckdir, "20", "opt_state"))
    with pytest.raises(CorruptCheckpointError, match=r"(?s)checkpoints/20 is incomplete.*resume_from=latest_valid"):
        _trainer(work).restore_or_init()
    assert sorted(os.listdir(ckdir)) == ["10", "20"]  # the strict default moves nothing
    t = _trainer(work, resume_from="latest_valid")
    with caplog.at_level(logging.WARNING, logger="dynin_jax.checkpoint"):
        state = t.restore_or_init()
    assert state.step == 10
    for k, v in _host(state.params).items():
        np.testing.assert_array_equal(v, pristine[1][10][0][k])
    assert any("resuming from step 10" in r.getMessage() and "step 20: " in r.getMessage()
               and "incomplete" in r.getMessage() for r in caplog.records)
    assert sorted(os.listdir(ckdir)) == ["10", "rejected"] and os.listdir(os.path.join(ckdir, "rejected")) == ["20"]
    # the resumed run saves step 20 again; the new step verifies
    t.ckpt.save(20, state.params, state.opt_state, policy_meta(t.cfg, STATS, step=20, micro_step=20))
    t.ckpt.wait()
    assert t.ckpt.all_steps() == [10, 20]
    t.ckpt.restore(20, t.abstract_params_sharded, t.abstract_opt)
    with pytest.raises(ValueError, match=r"resume_from='newest' must be one of \['latest', 'latest_valid'\]"):
        _trainer(work, resume_from="newest").restore_or_init()


def test_fallback_with_no_verified_step_raises_and_moves_nothing(work, faults):
    ckdir = os.path.join(work, "checkpoints")
    for step in ("10", "20"):
        faults.flip(faults.largest_data_file(os.path.join(ckdir, step, "params")))
    with pytest.raises(CorruptCheckpointError, match=r"(?s)no complete, verified step.*step 20: .*step 10: "):
        _trainer(work, resume_from="latest_valid").restore_or_init()
    assert sorted(os.listdir(ckdir)) == ["10", "20"]


def test_weights_only_load_and_policy_load_verify(pristine, work, tmp_path, faults):
    ckdir = os.path.join(work, "checkpoints")
    faults.flip(faults.largest_data_file(os.path.join(ckdir, "20", "params")))
    with pytest.raises(CorruptCheckpointError, match=r"checkpoints/20 \(step 20\) is damaged"):
        _trainer(str(tmp_path / "seg2"), init_weights_from=ckdir).restore_or_init()
    with pytest.raises(CorruptCheckpointError, match=r"checkpoints/20 \(step 20\) is damaged"):
        Policy.load(os.path.join(ckdir, "20"))


def test_a_step_saved_without_checksums_restores_with_a_warning(pristine, work, caplog):
    ckdir = os.path.join(work, "checkpoints")
    os.remove(os.path.join(ckdir, "10", checksums.FILENAME))
    t = _trainer(work)
    with caplog.at_level(logging.WARNING, logger="dynin_jax.checkpoint"):
        params, _, meta = t.ckpt.restore(10, t.abstract_params_sharded)
    assert meta["step"] == 10
    assert any("checkpoints/10 has no checksums.json" in r.getMessage() and "without verification" in r.getMessage()
               for r in caplog.records)
    for k, v in _host(params).items():
        np.testing.assert_array_equal(v, pristine[1][10][0][k])


def test_checksums_cover_every_file_and_array(pristine):
    step_dir = os.path.join(pristine[0], "checkpoints", "20")
    doc = json.load(open(os.path.join(step_dir, checksums.FILENAME)))
    files = {os.path.relpath(os.path.join(r, f), step_dir) for r, _, fs in os.walk(step_dir) for f in fs}
    assert set(doc["files"]) == files - {checksums.FILENAME}
    params, opt = pristine[1][20]
    assert set(doc["arrays"]) == {f"params/{k}" for k in params} | {f"opt_state/{k}" for k in opt}
    for k, v in params.items():
        assert doc["arrays"][f"params/{k}"] == {"shape": list(v.shape), "dtype": str(v.dtype),
                                                "hash": checksums.host_hash(v)}


def test_async_saves_get_their_checksums_once_finalized(tmp_path):
    ck = Checkpointer(str(tmp_path / "ck"), keep=2, async_save=True)
    tree = {"w": np.arange(12, dtype=np.float32).reshape(3, 4)}
    for step in (1, 2, 3):
        ck.save(step, tree, {"count": np.int32(step)}, {"step": step})
    ck.close()
    assert sorted(os.listdir(tmp_path / "ck")) == ["2", "3"]
    ck = Checkpointer(str(tmp_path / "ck"), keep=2)
    for step in (2, 3):
        doc = checksums.read(str(tmp_path / "ck" / str(step)))
        assert doc["arrays"]["params/w"]["hash"] == checksums.host_hash(tree["w"])
        params, opt, meta = ck.restore(step, {"w": jax.ShapeDtypeStruct((3, 4), np.float32)},
                                       {"count": jax.ShapeDtypeStruct((), np.int32)})
        assert meta == {"step": step} and int(opt["count"]) == step
    ck.close()
