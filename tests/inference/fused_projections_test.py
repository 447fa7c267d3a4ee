"""Fused q/k/v and gate/up weights (the decoding layout) compute the same model: forward, cached
forward and whole decodes against the stacked layout, on the real tiny transformer."""

import jax
import numpy as np
import pytest

from dynin_jax import model as model_lib
from dynin_jax.inference import DecodeSettings, fused_decode_params, make_decoder, model_backbone
from dynin_jax.model.layers import FUSED_LAYER_PARAMS

from inference_fakes import NUM_BINS, PO_GOAL, SPACE, po_goal_query

CFG = model_lib.ModelConfig.tiny(SPACE.total, init_std=0.15)


@pytest.fixture(scope="module")
def model():
    graphdef, params = model_lib.init(CFG, jax.random.key(0))
    return graphdef, params, fused_decode_params(params)


def test_fused_layout_is_the_stacked_weights_side_by_side(model):
    _, params, fused = model
    layers = fused["layers"]
    assert tuple(layers) == FUSED_LAYER_PARAMS
    L, D, A, F = CFG.n_layers, CFG.d_model, CFG.qkv_width, CFG.mlp_hidden
    assert layers["qkv_proj"].shape == (L, D, 3 * A) and layers["gate_up_proj"].shape == (L, D, 2 * F)
    b = params["blocks"]
    for i, name in enumerate(("q_proj", "k_proj", "v_proj")):
        np.testing.assert_array_equal(layers["qkv_proj"][..., i * A:(i + 1) * A], b[name]["kernel"].get_value())
    np.testing.assert_array_equal(layers["gate_up_proj"][..., :F], b["ff_proj"]["kernel"].get_value())
    np.testing.assert_array_equal(layers["gate_up_proj"][..., F:], b["up_proj"]["kernel"].get_value())
    np.testing.assert_array_equal(layers["ff_out"], b["ff_out"]["kernel"].get_value())
    # the state keeps embedding, ln_f and head, and no second copy of the layer weights
    slim = fused["state"]
    assert slim["blocks"]["q_proj"]["kernel"].get_value().shape == (L, 0)
    np.testing.assert_array_equal(slim["head"]["kernel"].get_value(), params["head"]["kernel"].get_value())


def test_fused_forward_and_cached_forward_match(model):
    graphdef, params, fused = model
    tokens = po_goal_query(2)
    valid = np.ones(tokens.shape, bool)
    valid[1, 5:7] = False
    h0, kv0 = model_lib.forward_with_kv(graphdef, params, tokens, valid)
    h1, kv1 = model_lib.forward_with_kv(graphdef, fused["state"], tokens, valid, layers=fused["layers"])
    np.testing.assert_allclose(h1, h0, atol=2e-5)
    np.testing.assert_allclose(kv1.k, kv0.k, atol=2e-5)
    np.testing.assert_allclose(kv1.v, kv0.v, atol=2e-5)
    act, ctx = PO_GOAL.active_positions(0), PO_GOAL.context_positions(0)
    cache = model_lib.take_positions(kv0, ctx)
    c0, _ = model_lib.forward_with_context(graphdef, params, tokens[:, act], cache, valid[:, act], positions=act)
    c1, _ = model_lib.forward_with_context(graphdef, fused["state"], tokens[:, act], cache, valid[:, act],
                                           positions=act, layers=fused["layers"])
    np.testing.assert_allclose(c1, c0, atol=2e-5)


@pytest.mark.parametrize("preset,cache", [("bl7", "prefix"), ("base", "none")])
def test_fused_decoder_commits_the_same_tokens(model, preset, cache):
    graphdef, params, fused = model
    tokens = po_goal_query(3, seed=5)
    settings = DecodeSettings.preset(preset, cache=cache)
    plain = make_decoder(model_backbone(graphdef), PO_GOAL, SPACE, settings, num_bins=NUM_BINS)
    fast = make_decoder(model_backbone(graphdef, fused_projections=True), PO_GOAL, SPACE, settings,
                        num_bins=NUM_BINS)
    r0, r1 = plain(params, tokens, jax.random.key(0)), fast(fused, tokens, jax.random.key(0))
    np.testing.assert_array_equal(np.asarray(r1.tokens), np.asarray(r0.tokens))
    np.testing.assert_array_equal(np.asarray(r1.evals), np.asarray(r0.evals))
    np.testing.assert_allclose(r1.spans["action"].confidence, r0.spans["action"].confidence, atol=1e-5)
