"""model_backbone pads every forward to a multiple of ROW_MULTIPLE (8) tokens (cuBLAS wants GEMM rows in
multiples of 8): the padded rows are masked out, so hidden states, K/V, cached steps and decoded tokens
equal the unpadded model's, in the stacked and the fused weight layouts."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dynin_jax import model as model_lib
from dynin_jax.inference import DecodeSettings, fused_decode_params, make_decoder, model_backbone
from dynin_jax.inference.backbone import ROW_MULTIPLE
from dynin_jax.inference.context_cache import mask_to_context
from dynin_jax.inference.decode import DECODE_COMPILER_OPTIONS

from inference_fakes import NUM_BINS, PO_GOAL, SPACE, model_reference_backbone, po_goal_query

CFG = model_lib.ModelConfig.tiny(SPACE.total, init_std=0.15)


@pytest.fixture(scope="module")
def model():
    graphdef, params = model_lib.init(CFG, jax.random.key(0))
    return graphdef, params, fused_decode_params(params)


@pytest.mark.parametrize("fused", [False, True])
def test_padded_forwards_equal_the_unpadded_model(model, fused):
    graphdef, params, fparams = model
    p = fparams if fused else params
    tokens = jnp.asarray(po_goal_query(2))
    assert PO_GOAL.length % ROW_MULTIPLE and PO_GOAL.active_positions(0).size % ROW_MULTIPLE  # 86, 35: padded
    want_h, want_kv = model_lib.forward_with_kv(graphdef, params, tokens)
    ctx, act = PO_GOAL.context_positions(0), PO_GOAL.active_positions(0)
    cache = model_lib.take_positions(want_kv, ctx)
    want_ctx = model_lib.forward_with_context(graphdef, params, tokens[:, act], cache, positions=act)[0]
    bb = model_backbone(graphdef, fused_projections=fused, context_attention_impl="xla")
    h, kv = jax.jit(bb.forward_kv)(p, tokens)
    np.testing.assert_allclose(jax.jit(bb.forward)(p, tokens), want_h, atol=2e-5)
    rows = -(-PO_GOAL.length // ROW_MULTIPLE) * ROW_MULTIPLE
    assert kv.k.shape == want_kv.k.shape[:2] + (rows,) + want_kv.k.shape[3:]
    # the padding rows stay in the cache, marked invalid
    np.testing.assert_array_equal(kv.valid, np.arange(rows)[None].repeat(2, 0) < PO_GOAL.length)
    np.testing.assert_allclose(h, want_h, atol=2e-5)
    np.testing.assert_allclose(kv.k[:, :, :PO_GOAL.length], want_kv.k, atol=2e-5)
    np.testing.assert_allclose(kv.v[:, :, :PO_GOAL.length], want_kv.v, atol=2e-5)
    # a cached step of the 35 active rows (run as 40) over that padded cache with only the context as keys
    step = jax.jit(bb.forward_into_cache, static_argnums=2)
    step_h, written = step(p, tokens[:, act], tuple(act), mask_to_context(kv, ctx))
    np.testing.assert_allclose(step_h, want_ctx, atol=2e-5)
    # it wrote the active rows' own K/V and nothing into the pad rows
    np.testing.assert_allclose(written.k[:, :, :PO_GOAL.length], want_kv.k, atol=2e-5)
    np.testing.assert_array_equal(written.k[:, :, PO_GOAL.length:], kv.k[:, :, PO_GOAL.length:])


@pytest.mark.parametrize("preset", ["bl7", "base"])
def test_padded_decoder_commits_the_same_tokens(model, preset):
    graphdef, params, _ = model
    tokens = po_goal_query(2)
    out = {}
    for name, bb in (("unpadded", model_reference_backbone(graphdef)), ("padded", model_backbone(graphdef))):
        dec = make_decoder(bb, PO_GOAL, SPACE, DecodeSettings.preset(preset), num_bins=NUM_BINS)
        r = dec(params, tokens, jax.random.key(3))
        out[name] = (np.asarray(r.tokens), np.asarray(r.evals))
    np.testing.assert_array_equal(out["unpadded"][0], out["padded"][0])
    np.testing.assert_array_equal(out["unpadded"][1], out["padded"][1])


def test_decoders_pass_their_compiler_options_to_xla(model):
    import inspect
    graphdef, params, _ = model
    default = inspect.signature(make_decoder).parameters["compiler_options"].default
    assert default == DECODE_COMPILER_OPTIONS == {"xla_gpu_enable_triton_gemm": False}
    # an option XLA does not know fails at compile time: proof that the options reach the compiler
    dec = make_decoder(model_backbone(graphdef), PO_GOAL, SPACE, DecodeSettings.preset("bl7"), num_bins=NUM_BINS,
                       compiler_options={"xla_no_such_option_dynin": True})
    with pytest.raises(Exception, match="xla_no_such_option_dynin"):
        dec(params, po_goal_query(1), jax.random.key(0))
