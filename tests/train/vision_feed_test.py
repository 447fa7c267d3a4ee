"""The trainer's data feed with a frozen learned image tokenizer loaded by path (data.vision_tokenizer)."""

import importlib.util
import os

import numpy as np
import pytest

from dynin_jax.objectives import Objective, make_layouts
from dynin_jax.tokens import Modality
from dynin_jax.train import config as config_lib
from dynin_jax.train.data_feed import build_feed

from config_test import ROOT, load_stage1


@pytest.fixture(scope="module")
def tokenizer_dir(tmp_path_factory):
    from dynin_jax.train.tokenizer.trainer import run
    spec = importlib.util.spec_from_file_location("tok", os.path.join(ROOT, "configs", "tokenizer_mjx.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    cfg = mod.get_config("tiny,steps=2").to_dict()
    cfg["run"].update(eval_every=2, save_every=2, log_every=1)
    cfg["data"].update(reach_episodes=4, heldout_size=8)
    workdir = str(tmp_path_factory.mktemp("tok"))
    run(cfg, workdir)
    return workdir


def test_feed_encodes_images_with_the_frozen_tokenizer(tokenizer_dir):
    d = load_stage1("tiny")
    d["data"].update(num_episodes=4, batch_size=2, vision_tokenizer=tokenizer_dir)
    cfg = config_lib.from_dict(d)
    feed = build_feed(cfg, make_layouts(cfg.layout))
    batch = feed.batch(Objective.GP, 0, 0)
    space = cfg.token_space()
    lo, hi = space.range(Modality.VISION)
    image = batch["tokens"][:, feed.layouts[Objective.GP].span("image").slice]
    assert image.shape == (2, 16) and ((image >= lo) & (image < hi)).all()


def test_missing_tokenizer_path_is_a_clear_error():
    d = load_stage1("tiny")
    d["data"].update(num_episodes=2, vision_tokenizer="/nonexistent/tok")
    cfg = config_lib.from_dict(d)
    with pytest.raises(FileNotFoundError, match="data.vision_tokenizer='/nonexistent/tok'"):
        build_feed(cfg, make_layouts(cfg.layout))


def test_policy_resolves_the_same_tokenizer_path_as_training(tokenizer_dir):
    # evaluate.py --checkpoint on a run trained with data.vision_tokenizer=PATH: the policy must
    # tokenize images exactly as the training feed did
    from dynin_jax.inference.policy import make_vision_tokenizer
    from dynin_jax.train.data_feed import vision_encoder
    d = load_stage1("tiny")
    d["data"].update(num_episodes=2, vision_tokenizer=tokenizer_dir)
    cfg = config_lib.from_dict(d)
    space = cfg.token_space()
    train_encode, n = vision_encoder(cfg, space)
    vis = make_vision_tokenizer(tokenizer_dir, cfg, space)
    images = np.random.default_rng(0).integers(0, 256, (3, 32, 32, 3), dtype=np.uint8)
    assert vis.num_tokens(32, 32) == n == 16
    np.testing.assert_array_equal(vis.encode(images), train_encode(images))
    assert vis.decode(vis.encode(images)).shape == images.shape
    with pytest.raises(ValueError, match="not a tokenizer checkpoint directory"):
        make_vision_tokenizer("/nonexistent/tok", cfg, space)
