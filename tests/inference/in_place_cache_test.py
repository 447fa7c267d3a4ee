"""Cached steps that write their own K/V into the cache before attending (`forward_into_cache`, what
`model_backbone`'s cached steps run): one softmax over the whole cache must give the full forward's rows
(stale values in the written rows do not leak), leave every other row as it was, and decode the same
tokens as the two-part attention over a read-only cache."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dynin_jax import model as model_lib
from dynin_jax.inference import DecodeSettings, fused_decode_params, make_decoder, model_backbone
from dynin_jax.inference.backbone import GPU_CACHE_KERNEL, cached_step_attention
from dynin_jax.model.kv_forward import row_runs

from inference_fakes import NUM_BINS, PO_GOAL, SPACE, model_reference_backbone, po_goal_query

CFG = model_lib.ModelConfig.tiny(SPACE.total, init_std=0.15)


@pytest.fixture(scope="module")
def model():
    return model_lib.init(CFG, jax.random.key(2))


def test_row_runs_split_rows_into_consecutive_runs():
    assert row_runs([3, 4, 5, 9, 10, 2]) == ((0, 3, 3), (3, 9, 2), (5, 2, 1))
    assert row_runs([7]) == ((0, 7, 1),)


@pytest.mark.parametrize("scan,fused,impl", [(True, False, "xla"), (True, True, "xla"), (False, False, "xla"),
                                             (False, True, "xla"), (True, True, "pallas:16x2"),
                                             (False, False, "pallas:32x1")])
def test_in_place_step_equals_the_full_forward(model, scan, fused, impl):
    _, params = model
    graphdef = model_lib.init(dataclasses.replace(CFG, scan_layers=scan), jax.random.key(2))[0]
    kw = {}
    if fused:
        f = fused_decode_params(params)
        params, kw = f["state"], {"layers": f["layers"]}
    tokens = jnp.asarray(po_goal_query(2, seed=7))
    want_h, kv = model_lib.forward_with_kv(graphdef, params, tokens, **kw)
    act = PO_GOAL.active_positions(0)
    rows = np.zeros(PO_GOAL.length, bool)
    rows[PO_GOAL.context_positions(0)] = True
    stale = 1e3 * jax.random.normal(jax.random.key(9), kv.k.shape, kv.k.dtype)  # garbage in the target rows
    keep = jnp.asarray(rows)[None, None, :, None, None]
    cache = model_lib.KVCache(jnp.where(keep, kv.k, stale), jnp.where(keep, kv.v, -stale),
                              jnp.broadcast_to(jnp.asarray(rows), (2, rows.size)))
    fn = jax.jit(lambda t, c: model_lib.forward_into_cache(graphdef, params, t, c, positions=act, rows=act,
                                                           attention_impl=impl, **kw))
    h, new = fn(tokens[:, act], cache)
    np.testing.assert_allclose(h, want_h[:, act], atol=2e-5)
    np.testing.assert_allclose(new.k, kv.k, atol=2e-5)  # written rows are the step's own K/V, others untouched
    np.testing.assert_allclose(new.v, kv.v, atol=2e-5)
    np.testing.assert_array_equal(new.valid, cache.valid)
    two_part = model_lib.forward_with_context(graphdef, params, tokens[:, act],
                                              model_lib.take_positions(kv, PO_GOAL.context_positions(0)),
                                              positions=act, **kw)[0]
    np.testing.assert_allclose(h, two_part, atol=2e-5)


def _decode_alike(params, tokens, settings, key, backbone_a, backbone_b):
    """Decode the same query on two backbones; both must commit the same tokens."""
    a, b = (make_decoder(bb, PO_GOAL, SPACE, settings, num_bins=NUM_BINS)(params, tokens, key)
            for bb in (backbone_a, backbone_b))
    np.testing.assert_array_equal(b.tokens, a.tokens)
    np.testing.assert_array_equal(b.evals, a.evals)
    np.testing.assert_allclose(b.spans["action"].confidence, a.spans["action"].confidence, atol=1e-5)


@pytest.mark.parametrize("preset,refresh", [("bl7", False), ("base", False), ("bl7", True)])
def test_in_place_decoder_commits_the_same_tokens(model, preset, refresh):
    graphdef, params = model
    settings = DecodeSettings.preset(preset).replace(refresh_blocks=refresh)
    _decode_alike(params, po_goal_query(3, seed=8), settings, jax.random.key(4),
                  model_reference_backbone(graphdef, two_part=True), model_backbone(graphdef))


def test_pallas_cache_kernel_decodes_the_same_tokens(model):
    graphdef, params = model
    _decode_alike(params, po_goal_query(2, seed=11), DecodeSettings.preset("bl7"), jax.random.key(5),
                  model_backbone(graphdef, context_attention_impl="xla"),
                  model_backbone(graphdef, context_attention_impl="pallas:16x2"))


def test_bad_rows_and_modes_are_named(model):
    graphdef, params = model
    tokens = jnp.asarray(po_goal_query(1))
    _, kv = model_lib.forward_with_kv(graphdef, params, tokens)
    act = PO_GOAL.active_positions(0)
    with pytest.raises(ValueError, match="rows must be 1-D with 1..35 cache rows in \\[0, 86\\)"):
        model_lib.forward_into_cache(graphdef, params, tokens[:, act], kv, positions=act, rows=act + 60)
    with pytest.raises(ValueError, match="KV cache k .* must be \\[L=4, B=1, S, N=4, H=32\\]"):
        model_lib.forward_into_cache(graphdef, params, tokens[:, act], kv._replace(k=kv.k[:1], v=kv.v[:1]),
                                     positions=act, rows=act)
    with pytest.raises(ValueError, match="attention_impl='triton' must be 'xla' or 'cudnn' or 'pallas\\[:blocks\\]'"):
        model_lib.forward_into_cache(graphdef, params, tokens[:, act], kv, positions=act, rows=act,
                                     attention_impl="triton")
    with pytest.raises(ValueError, match="attention_impl='pallas' must be 'xla' or 'cudnn'$"):
        model_lib.forward_with_context(graphdef, params, tokens[:, act], kv, positions=act, attention_impl="pallas")
    for bad, msg in (("cudnn", "expected auto, xla, pallas or pallas:<blocks>"), ("pallas:0x2", "expected 'block_k")):
        with pytest.raises(ValueError, match=msg):
            model_backbone(graphdef, context_attention_impl=bad)


def test_auto_picks_the_pallas_kernel_only_on_a_gpu():
    assert cached_step_attention("auto", 128, backend="gpu") == GPU_CACHE_KERNEL
    assert cached_step_attention("auto", 96, backend="gpu") == "xla"  # the kernel needs a power of two
    assert cached_step_attention("auto", 128, backend="cpu") == "xla"  # would only be interpreted
    assert cached_step_attention("pallas:32x2", 128, backend="gpu") == "pallas:32x2"


def test_benchmark_flag_checks_the_tiling_when_parsed():
    import argparse
    from benchmarks.decode_latency import _context_attention
    assert [_context_attention(t) for t in ("auto", "xla", "pallas", "pallas:64x8")] == \
        ["auto", "xla", "pallas", "pallas:64x8"]
    for bad, msg in (("pallas:0x2", "expected 'block_k"), ("triton", "expected auto, xla, pallas")):
        with pytest.raises(argparse.ArgumentTypeError, match=msg):
            _context_attention(bad)
