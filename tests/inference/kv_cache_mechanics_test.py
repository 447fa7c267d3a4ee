"""Context reuse is exact as a mechanism: with context K/V taken from a full forward of the same
sequence, the recomputed target rows equal that forward's, so any gap at decoding comes only from
stale context K/V. Runs the real tiny transformer."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dynin_jax import model as model_lib
from dynin_jax.inference import DecodeSettings, make_decoder, model_backbone

from inference_fakes import NUM_BINS, PO_GOAL, SPACE, po_goal_query

CFG = model_lib.ModelConfig.tiny(SPACE.total, init_std=0.15)


@pytest.fixture(scope="module")
def model():
    return model_lib.init(CFG, jax.random.key(0))


@pytest.mark.parametrize("window", [0, 3])
@pytest.mark.parametrize("partly_decoded", [False, True])
def test_cached_target_logits_equal_full_forward(model, window, partly_decoded):
    graphdef, params = model
    tokens = po_goal_query(2)
    if partly_decoded:  # some targets already committed: the cache must come from this same sequence
        a = PO_GOAL.span("action")
        tokens[:, a.start:a.start + 10] = SPACE.action_start + np.arange(10)
    valid = np.ones(tokens.shape, bool)
    valid[1, 5:7] = False  # padding holes in the context of one row
    hidden, kv = model_lib.forward_with_kv(graphdef, params, tokens, valid)
    np.testing.assert_allclose(hidden, model_lib.final_hidden(graphdef, params, tokens, valid), atol=2e-5)
    act = PO_GOAL.active_positions(window)
    ctx = PO_GOAL.context_positions(window)
    assert np.intersect1d(act, ctx).size == 0 and act.size + ctx.size == PO_GOAL.length
    cache = model_lib.take_positions(kv, ctx)
    h_act, own = model_lib.forward_with_context(graphdef, params, tokens[:, act], cache, valid[:, act], positions=act)
    np.testing.assert_allclose(h_act, hidden[:, act], atol=2e-5)
    np.testing.assert_allclose(own.k, kv.k[:, :, act], atol=2e-5)
    full_logits = model_lib.apply(graphdef, params, tokens, valid)
    lo, hi = SPACE.action_range(NUM_BINS)
    tgt = np.searchsorted(act, PO_GOAL.target_positions())
    np.testing.assert_allclose(model_lib.project_logits(params, h_act[:, tgt], lo, hi),
                               full_logits[:, PO_GOAL.target_positions(), lo:hi], atol=1e-4)


def test_cache_layout_is_positions_before_heads_and_a_wrong_layout_is_rejected(model):
    graphdef, params = model
    tokens = po_goal_query(2)
    _, kv = model_lib.forward_with_kv(graphdef, params, tokens)
    want = (CFG.n_layers, 2, PO_GOAL.length, CFG.n_heads, CFG.head_dim)
    assert kv.k.shape == kv.v.shape == want and kv.length == PO_GOAL.length
    ctx = PO_GOAL.context_positions(0)
    cache = model_lib.take_positions(kv, ctx)
    assert cache.k.shape == want[:2] + (ctx.size,) + want[3:]
    act = PO_GOAL.active_positions(0)
    old = model_lib.KVCache(cache.k.swapaxes(2, 3), cache.v.swapaxes(2, 3))  # [L, B, N, C, H]
    with pytest.raises(ValueError, match=re.escape(f"must be [L={CFG.n_layers}, B=2, C, N={CFG.n_heads}, "
                                                   f"H={CFG.head_dim}]")):
        model_lib.forward_with_context(graphdef, params, tokens[:, act], old, positions=act)


def test_two_part_attention_equals_concatenated_keys():
    rng = np.random.default_rng(1)
    from dynin_jax.model.attention import attention_with_context, dot_product_attention
    q, k, v = (jnp.asarray(rng.normal(size=(2, 5, 3, 8)), jnp.float32) for _ in range(3))
    kc, vc = (jnp.asarray(rng.normal(size=(2, 9, 3, 8)), jnp.float32) for _ in range(2))  # [B, C, N, H]
    cval = jnp.asarray(rng.uniform(size=(2, 9)) > 0.3)
    got = attention_with_context(q, k, v, None, kc, vc, cval, "xla")  # the cache layout
    # reference: full attention over [context; own] with the context mask
    keys, values = jnp.concatenate([kc, k], 1), jnp.concatenate([vc, v], 1)
    mask = jnp.concatenate([cval, jnp.ones((2, 5), bool)], 1)
    want = jax.nn.dot_product_attention(q, keys, values, mask=mask[:, None, None, :])
    np.testing.assert_allclose(got, want, atol=1e-5)
    # no context at all: equals plain self-attention
    none = attention_with_context(q, k, v, None, kc, vc, jnp.zeros((2, 9), bool),
                                  "xla")
    np.testing.assert_allclose(none, dot_product_attention(q, k, v, None), atol=1e-5)


def test_bl1_with_block_refresh_equals_no_cache(model):
    """BL1 + refresh at every block: every step rebuilds the cache, so decoding is exactly no-cache."""
    graphdef, params = model
    tokens = po_goal_query(2, seed=3)
    bb = model_backbone(graphdef)
    exact = make_decoder(bb, PO_GOAL, SPACE, DecodeSettings.preset("bl1", cache="none"), num_bins=NUM_BINS)
    fresh = make_decoder(bb, PO_GOAL, SPACE, DecodeSettings.preset("bl1", cache="prefix", refresh_blocks=True),
                         num_bins=NUM_BINS)
    stale = make_decoder(bb, PO_GOAL, SPACE, DecodeSettings.preset("bl1", cache="prefix"), num_bins=NUM_BINS)
    r0, r1, r2 = (d(params, tokens, jax.random.key(0)) for d in (exact, fresh, stale))
    np.testing.assert_array_equal(np.asarray(r1.tokens), np.asarray(r0.tokens))
    np.testing.assert_allclose(r1.spans["action"].confidence, r0.spans["action"].confidence, atol=1e-5)
    # the stale cache agrees on the first token (step 0 is a full forward) and runs the same steps
    a0 = PO_GOAL.span("action").start
    np.testing.assert_array_equal(np.asarray(r2.tokens)[:, a0], np.asarray(r0.tokens)[:, a0])
    assert int(r2.loop_evals) == int(r0.loop_evals) == 35


def test_cache_mode_validation():
    with pytest.raises(ValueError, match="did you mean 'prefix'"):
        DecodeSettings(cache="prefx")
    with pytest.raises(ValueError, match="leaves no context"):
        make_decoder(model_backbone(None), PO_GOAL, SPACE, DecodeSettings(refresh_window=500), num_bins=NUM_BINS)
