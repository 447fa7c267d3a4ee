"""Config parsing: the shipped configs load, unknown keys fail with hints, cross-field checks."""

import importlib.util
import os

import pytest

from dynin_jax.train import config as config_lib
from dynin_jax.train.sharding import mesh_shape

ROOT = os.path.join(os.path.dirname(__file__), "..", "..")


def load_stage1(arg=""):
    spec = importlib.util.spec_from_file_location("stage1", os.path.join(ROOT, "configs", "stage1_oxe.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    # "tiny" means the in-memory generator here (the OXE-path default has its own tests)
    return mod.get_config("tiny,data=synthetic" if arg == "tiny" else arg).to_dict()


def test_paper_recipe_values():
    cfg = config_lib.from_dict(load_stage1())
    o = cfg.optim
    assert (o.peak_lr, o.b1, o.b2, o.weight_decay, o.warmup_steps, o.accum_steps, o.grad_clip) == (
        2e-5, 0.9, 0.95, 0.01, 4000, 8, 1.0)
    assert cfg.tokens.num_bins == 256 and cfg.token_space().total == 139520
    assert cfg.layout.action_len == 35 and cfg.objectives.bin_mae_beta == 0.2
    m = cfg.model_config()
    assert (m.d_model, m.n_layers, m.n_heads, m.head_dim, m.mlp_hidden, m.vocab_size) == (
        4096, 32, 32, 128, 12288, 139520)
    seg2 = config_lib.from_dict(load_stage1("segment=2"))
    assert dict(seg2.objectives.lambdas) == {"po": 1.0, "wm": 0.2, "tu": 0.05, "gp": 0.2}
    assert seg2.optim.total_steps == 5800


def test_tiny_variant_is_small():
    cfg = config_lib.from_dict(load_stage1("tiny"))
    assert cfg.token_space().name == "tiny" and cfg.data.source == "synthetic"
    assert cfg.model_config().num_params() < 5e6


def test_unknown_keys_and_variants():
    d = load_stage1("tiny")
    d["optim"]["peak_lrr"] = 1.0
    with pytest.raises(ValueError, match=r"optim.peak_lrr \(did you mean optim.peak_lr\?\)"):
        config_lib.from_dict(d)
    with pytest.raises(ValueError, match="unknown config sections"):
        config_lib.from_dict({**load_stage1("tiny"), "extra": {}})
    with pytest.raises(ValueError, match="unknown config variant"):
        load_stage1("huge")


def test_cross_field_checks_name_both_fields():
    d = load_stage1("tiny")
    d["layout"]["action_len"] = 30
    with pytest.raises(ValueError, match=r"layout.action_len=30 is not data.action_horizon\*data.action_dim"):
        config_lib.from_dict(d)
    d = load_stage1("tiny")
    d["tokens"]["num_bins"] = 1000
    with pytest.raises(ValueError, match="tokens.num_bins=1000"):
        config_lib.from_dict(d)
    d = load_stage1("tiny")
    d["objectives"]["exposure"] = {"po": 1.0, "xx": 1.0}
    with pytest.raises(ValueError, match="unknown objective"):
        config_lib.from_dict(d)


@pytest.mark.parametrize("sizes, n, expected", [
    ((-1, 1, 1), 8, (8, 1, 1)), ((1, 1, 1), 8, (1, 1, 1)), ((2, 2, 1), 8, (2, 2, 1)), ((1, -1, 2), 8, (1, 4, 2)), ((2, 2, 2), 8, (2, 2, 2)), ((1, 1, 1), 1, (1, 1, 1))])
def test_mesh_fill(sizes, n, expected):
    assert mesh_shape(config_lib.MeshSection(*sizes), n) == expected


@pytest.mark.parametrize("sizes, match", [((-1, -1, 1), "at most one"), ((3, -1, 1), "not divisible"),
                                          ((4, 4, 1), "16 > 8 devices"), ((0, 1, 1), "positive")])
def test_mesh_errors(sizes, match):
    with pytest.raises(ValueError, match=match):
        mesh_shape(config_lib.MeshSection(*sizes), 8)
