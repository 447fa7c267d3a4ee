"""io.checkpoint.read_meta_at: the meta item of a checkpoint directory's latest step or of one step directory,
and a CheckpointError naming the path when there is none."""

import os

import jax.numpy as jnp
import pytest

from dynin_jax.io.checkpoint import CheckpointError, read_meta_at, save_weights
from dynin_jax.io.config import load_config_file
from dynin_jax.train import config as config_lib

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def test_latest_step_and_step_directory_give_their_own_meta(tmp_path):
    spec = os.path.join(ROOT, "configs", "stage1_oxe.py") + ":tiny,data=synthetic"
    cfg = config_lib.from_dict(load_config_file(spec))
    ck = str(tmp_path / "checkpoints")
    for step in (3, 7):
        save_weights(ck, cfg, {"w": jnp.full((3,), float(step))}, {}, step=step)
    assert read_meta_at(ck)["step"] == 7
    assert read_meta_at(os.path.join(ck, "3"))["step"] == 3
    assert read_meta_at(ck)["token_space"] == cfg.token_space().to_dict()
    with pytest.raises(CheckpointError, match="does not exist"):
        read_meta_at(str(tmp_path / "nowhere"))
