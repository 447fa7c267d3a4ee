"""The LFQ tokenizer trainer on the tiny config: reconstruction loss falls, metrics and checkpoints
are written, `load_tokenizer` reads the result back, resume continues; config and data sources."""

import importlib.util
import os

import jax
import numpy as np
import pytest

from dynin_jax.io.metrics import read_metrics
from dynin_jax.tokenizers.vision.checkpoint_io import load_tokenizer
from dynin_jax.tokenizers.vision.image_metrics import psnr
from dynin_jax.tokens import TokenSpace
from dynin_jax.train.tokenizer import trainer as lfq_trainer
from dynin_jax.train.tokenizer.config import from_dict
from dynin_jax.train.tokenizer.image_sources import heldout_images, make_image_source
from dynin_jax.train.tokenizer.scenes import render_scenes

_ROOT = os.path.join(os.path.dirname(__file__), "..", "..")


def load_config(arg=""):
    spec = importlib.util.spec_from_file_location("tokenizer_mjx", os.path.join(_ROOT, "configs", "tokenizer_mjx.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.get_config(arg).to_dict()


def tiny(max_steps=20):
    d = load_config("tiny")
    d["data"].update(batch_size=8, heldout_size=16)
    d["optim"].update(warmup_steps=2, total_steps=40)
    d["run"].update(max_steps=max_steps, log_every=5, eval_every=20, save_every=10, progress=False,
                    tensorboard=False)
    return d


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    workdir = str(tmp_path_factory.mktemp("tok"))
    last = lfq_trainer.run(tiny(), workdir)
    return workdir, last


def test_reconstruction_loss_falls_and_metrics_are_logged(trained):
    workdir, last = trained
    rows = read_metrics(os.path.join(workdir, "metrics.jsonl"))
    assert [r["step"] for r in rows] == [5, 10, 15, 20]
    assert rows[-1]["l1"] < 0.7 * rows[0]["l1"] and rows[-1]["l2"] < 0.7 * rows[0]["l2"], (rows[0], rows[-1])
    for k in ("loss", "lfq_commit", "lfq_entropy", "lfq_batch_entropy", "grad_norm", "train_usage",
              "train_perplexity", "images_per_s"):
        assert np.isfinite(rows[-1][k]), k
    for k in ("eval/psnr", "eval/ssim", "eval/usage", "eval/perplexity"):
        assert k in last and np.isfinite(last[k]), k
    assert 0 < last["eval/usage"] <= 1 and 1 <= last["eval/perplexity"] <= 256


def test_load_tokenizer_reads_the_trained_checkpoint(trained):
    workdir, last = trained
    encode, decode, info = load_tokenizer(workdir)  # a workdir resolves to its latest checkpoint
    space = TokenSpace.tiny()
    assert info["step"] == 20 and info["vision_start"] == space.vision_start and info["codebook_size"] == 256
    assert info["num_tokens"](32, 32) == 16
    held = heldout_images("reach", num=16, image_size=32, seed=0)
    ids = encode(held)
    lo, hi = space.range(1)
    assert ids.shape == (16, 16) and ids.dtype == np.int32 and ids.min() >= lo and ids.max() < hi
    recon = decode(ids)
    assert recon.shape == held.shape and recon.dtype == np.uint8
    # the trainer's eval went through the same uint8 -> ids -> uint8 path
    np.testing.assert_allclose(psnr(held, recon).mean(), last["eval/psnr"], rtol=1e-4)
    assert info["meta"]["eval"]["psnr"] == pytest.approx(last["eval/psnr"])


def test_resume_continues_from_the_last_checkpoint(trained, tmp_path):
    import shutil
    workdir = str(tmp_path / "resume")
    shutil.copytree(trained[0], workdir)
    frames = []

    def source(step):  # a custom image source: records which steps it was asked for
        frames.append(step)
        return np.full((8, 32, 32, 3), 100, np.uint8)

    last = lfq_trainer.run(tiny(max_steps=25), workdir, image_source=source,
                           heldout=np.full((16, 32, 32, 3), 100, np.uint8))  # fixture's eval shape
    assert frames == [20, 21, 22, 23, 24] and last["step"] == 25


def test_config_variants_and_errors():
    for arg, tokens in (("", 256), ("downsample=16", 64), ("tiny", 16)):
        cfg = from_dict(load_config(arg))
        assert cfg.magvit_config().num_tokens(cfg.data.image_size, cfg.data.image_size) == tokens
    assert from_dict(load_config("")).magvit_config().bits == 13
    d = load_config("tiny")
    d["loss"]["entropi"] = 0.1
    with pytest.raises(ValueError, match=r"loss.entropi \(did you mean loss.entropy\?\)"):
        from_dict(d)
    d = load_config("tiny")
    d["model"]["bits"] = 13
    with pytest.raises(ValueError, match="vision_size=256"):
        from_dict(d)
    d = load_config("tiny")
    d["data"]["image_size"] = 36
    with pytest.raises(ValueError, match="multiple of the downsampling factor 8"):
        from_dict(d)
    with pytest.raises(ValueError, match="unknown config variant"):
        load_config("bogus=1")


def test_image_sources_are_deterministic_and_disjoint():
    src = make_image_source("reach", batch_size=4, image_size=32, seed=0, reach_episodes=4)
    assert np.array_equal(src(3), src(3)) and not np.array_equal(src(3), src(4))
    a = np.asarray(render_scenes(jax.random.key(0), 3, 32))
    b = np.asarray(render_scenes(jax.random.key(0), 3, 32))
    assert a.shape == (3, 32, 32, 3) and a.dtype == np.uint8 and np.array_equal(a, b)
    assert not np.array_equal(a[0], a[1]) and a.std() > 10  # scenes differ and have content
    with pytest.raises(ValueError, match="data.source='sim'"):
        make_image_source("sim", batch_size=1, image_size=32)
