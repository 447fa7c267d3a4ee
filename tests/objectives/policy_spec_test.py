"""PolicySpec: what a checkpoint tells its policy (layout, bins, chunk, image size, tokenizers), written by the
trainer and read by Policy.load; older checkpoints without it fall back to their training config."""

import os

import pytest

from dynin_jax.objectives import LayoutConfig
from dynin_jax.objectives.policy_spec import PolicySpec
from dynin_jax.recipes.libero import load_config
from dynin_jax.train import config as config_lib

ROOT = os.path.join(os.path.dirname(__file__), "..", "..")


def _cfg():
    d = load_config(os.path.join(ROOT, "configs", "stage1_oxe.py") + ":tiny,data=synthetic")
    d.pop("config_spec")
    return config_lib.from_dict(d)


def test_spec_of_a_training_config_and_its_round_trip():
    cfg = _cfg()
    spec = PolicySpec.of(cfg)
    assert spec.layout == cfg.layout and spec.num_bins == cfg.tokens.num_bins == 32
    assert (spec.action_horizon, spec.action_dim, spec.image_size) == (5, 7, 32)
    assert (spec.text_tokenizer, spec.vision_tokenizer, spec.patch) == ("byte", "color_grid", 8)
    assert PolicySpec.from_dict(spec.to_dict()) == spec and PolicySpec.of(spec) is spec
    assert PolicySpec.from_meta({"policy_spec": spec.to_dict()}) == spec
    assert PolicySpec.from_meta({"config": cfg.to_dict()}) == spec  # a checkpoint from before the spec


def test_bad_specs_are_named():
    spec = PolicySpec.of(_cfg())
    with pytest.raises(ValueError, match="neither 'policy_spec' nor 'config'"):
        PolicySpec.from_meta({"step": 3})
    with pytest.raises(ValueError, match=r"unknown keys \['extra'\]"):
        PolicySpec.from_dict({**spec.to_dict(), "extra": 1})
    with pytest.raises(ValueError, match="action_len=35 is not action_horizon x action_dim = 4 x 7"):
        PolicySpec(layout=LayoutConfig(image_tokens=4, instruction_len=8, action_len=35), num_bins=32,
                   action_horizon=4, action_dim=7, image_size=32, text_tokenizer="byte", vision_tokenizer="color_grid")
