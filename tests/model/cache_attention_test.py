"""dynin_jax.model.cache_attention: the Pallas kernel of a cached step (interpreted on CPU) against a
numpy softmax, over key masks with holes, key splits that hold no key, and a layer of a stacked cache."""

import numpy as np
import pytest
import jax
import jax.numpy as jnp

from dynin_jax.model.attention import attention_over_layer_cache, pallas_blocks
from dynin_jax.model.cache_attention import CacheAttentionBlocks, cache_attention


def _numpy_attention(q, k, v, valid):
    """q [B, T, N, H]; k, v [B, S, N, H]; valid bool[B, S] -> [B, T, N, H] (0 where a row has no key)."""
    q, k, v = (np.asarray(a, np.float64) for a in (q, k, v))
    x = np.einsum("btnh,bsnh->bnts", q, k) / np.sqrt(q.shape[-1])
    x = np.where(valid[:, None, None, :], x, -np.inf)
    m = x.max(-1, keepdims=True)
    p = np.exp(x - np.where(np.isfinite(m), m, 0.0))
    den = p.sum(-1, keepdims=True)
    p = p / np.where(den > 0, den, 1.0)
    return np.einsum("bnts,bsnh->btnh", p, v)


def _inputs(b, t, n, s, h, seed=0, dtype=np.float32):
    rng = np.random.default_rng(seed)
    q, k, v = (rng.normal(size=shape).astype(dtype) for shape in ((b, t, n, h), (b, s, n, h), (b, s, n, h)))
    valid = rng.random((b, s)) < 0.7  # holes anywhere
    return q, k, v, valid


@pytest.mark.parametrize("b,t,n,s,h,blocks", [
    (2, 5, 3, 83, 16, CacheAttentionBlocks(16, 1)),   # S not a multiple of block_k; T padded to 16 inside
    (1, 40, 2, 130, 32, CacheAttentionBlocks(32, 3)),  # the decode step's 40 rows; partials merged
    (2, 3, 2, 50, 16, CacheAttentionBlocks(16, 8)),    # splits 4..7 hold no key at all
])
def test_matches_numpy(b, t, n, s, h, blocks):
    q, k, v, valid = _inputs(b, t, n, s, h, seed=s)
    valid[-1, :] = False  # a batch row without any real key: zeros, not NaN
    got = cache_attention(jnp.asarray(q), jnp.asarray(k), jnp.asarray(v), jnp.asarray(valid), blocks=blocks)
    assert got.shape == (b, t, n, h) and got.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(got), _numpy_attention(q, k, v, valid), atol=2e-5, rtol=1e-4)
    assert not np.asarray(got[-1]).any()


def test_no_mask_means_every_key():
    q, k, v, _ = _inputs(1, 4, 2, 40, 16, seed=3)
    got = cache_attention(jnp.asarray(q), jnp.asarray(k), jnp.asarray(v), None, blocks=CacheAttentionBlocks(16, 2))
    np.testing.assert_allclose(np.asarray(got), _numpy_attention(q, k, v, np.ones((1, 40), bool)), atol=2e-5)


def test_reads_one_layer_of_a_stacked_cache_by_a_traced_index():
    layers = 3
    q, _, _, valid = _inputs(1, 6, 2, 45, 16, seed=5)
    rng = np.random.default_rng(6)
    k_all, v_all = (rng.normal(size=(layers, 1, 45, 2, 16)).astype(np.float32) for _ in range(2))
    fn = jax.jit(lambda q, k, v, i: attention_over_layer_cache(q, k, v, i, jnp.asarray(valid), "pallas:16x2"))
    for i in range(layers):
        got = fn(jnp.asarray(q), jnp.asarray(k_all), jnp.asarray(v_all), jnp.int32(i))
        np.testing.assert_allclose(np.asarray(got), _numpy_attention(q, k_all[i], v_all[i], valid), atol=2e-5)
    xla = attention_over_layer_cache(jnp.asarray(q), jnp.asarray(k_all), jnp.asarray(v_all), 1, jnp.asarray(valid))
    np.testing.assert_allclose(np.asarray(fn(jnp.asarray(q), jnp.asarray(k_all), jnp.asarray(v_all), 1)),
                               np.asarray(xla), atol=2e-5)


def test_bf16_keeps_fp32_softmax():
    q, k, v, valid = _inputs(1, 7, 2, 64, 32, seed=7)
    args = [jnp.asarray(a, jnp.bfloat16) for a in (q, k, v)]
    got = cache_attention(*args, jnp.asarray(valid), blocks=CacheAttentionBlocks(32, 2))
    assert got.dtype == jnp.bfloat16
    want = _numpy_attention(*(np.asarray(a, np.float64) for a in args), valid)
    np.testing.assert_allclose(np.asarray(got, np.float64), want, atol=2e-2)


def test_bad_shapes_and_tilings_are_named():
    q, k, v = jnp.zeros((1, 4, 2, 16)), jnp.zeros((1, 40, 2, 16)), jnp.zeros((1, 40, 2, 16))
    with pytest.raises(ValueError, match=r"keys \(1, 40, 3, 16\) .* must be \[B=1, S, N=2, H=16\]"):
        cache_attention(q, jnp.zeros((1, 40, 3, 16)), jnp.zeros((1, 40, 3, 16)))
    with pytest.raises(ValueError, match=r"key_valid \(1, 39\) must be \[B=1, S=40\]"):
        cache_attention(q, k, v, jnp.ones((1, 39), bool))
    with pytest.raises(ValueError, match="block_k=24 must be a power of two >= 16"):
        cache_attention(q, k, v, blocks=CacheAttentionBlocks(24))
    with pytest.raises(ValueError, match="layer=2 is outside the cache's 2 layers"):
        cache_attention(q, jnp.zeros((2, 1, 40, 2, 16)), jnp.zeros((2, 1, 40, 2, 16)), layer=2)
    with pytest.raises(ValueError, match="H=24 must be a power of two >= 16"):
        cache_attention(jnp.zeros((1, 4, 2, 24)), jnp.zeros((1, 40, 2, 24)), jnp.zeros((1, 40, 2, 24)))


def test_parse_round_trips_and_rejects():
    b = CacheAttentionBlocks.parse("64x8")
    assert b == CacheAttentionBlocks(64, 8, 4, 2) and CacheAttentionBlocks.parse(b.tag()) == b
    assert pallas_blocks("pallas:64x8") == b and pallas_blocks("pallas") == CacheAttentionBlocks()
    with pytest.raises(ValueError, match="impl='xla' is not 'pallas' or 'pallas:<blocks>'"):
        pallas_blocks("xla")
    for bad in ("", "64xx2", "0x2", "1x2x3x4x5", "a"):
        with pytest.raises(ValueError, match="expected 'block_k"):
            CacheAttentionBlocks.parse(bad)
