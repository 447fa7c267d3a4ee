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
    from dynin_jax.tokenizers.vision.lfq_trainer import run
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
