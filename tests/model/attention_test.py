"""Masked bidirectional attention against numpy; the cuDNN path against XLA when a GPU is present."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dynin_jax.model.attention import dot_product_attention
from llada_numpy_ref import np_attention


def _qkv(key, b=2, t=10, n=3, h=16, dtype=jnp.float32):
    q, k, v = (2 * jax.random.normal(kk, (b, t, n, h), dtype) for kk in jax.random.split(key, 3))
    return q, k, v


def test_xla_masked_matches_numpy_and_zeroes_pad_queries():
    q, k, v = _qkv(jax.random.key(0))
    valid = np.ones((2, 10), bool)
    valid[0, 6:] = False
    valid[1, [1, 4]] = False
    out = np.asarray(dot_product_attention(q, k, v, jnp.asarray(valid), "xla"))
    ref = np_attention(*(np.asarray(a, np.float64) for a in (q, k, v)), valid)
    np.testing.assert_allclose(out[valid], ref[valid], atol=1e-5)
    assert (out[~valid] == 0).all()
    # unmasked is different (the mask does something)
    full = np.asarray(dot_product_attention(q, k, v, None, "xla"))
    np.testing.assert_allclose(full, np_attention(*(np.asarray(a, np.float64) for a in (q, k, v)),
                                                  np.ones_like(valid)), atol=1e-5)
    assert np.abs(full[0, :6] - out[0, :6]).max() > 1e-3


def test_unknown_impl():
    q, k, v = _qkv(jax.random.key(1))
    with pytest.raises(ValueError, match="impl"):
        dot_product_attention(q, k, v, None, "flash")


def test_cudnn_path_passes_key_lengths_only(monkeypatch):
    """The cuDNN call gets each row's valid count as key lengths and no query lengths (pad query rows are
    attended, not masked: no valid row reads them); without a mask it gets neither (the unmasked kernel)."""
    seen = []

    def fake(q, k, v, **kw):
        seen.append(kw)
        return q
    monkeypatch.setattr(jax.nn, "dot_product_attention", fake)
    q, k, v = _qkv(jax.random.key(3), b=3, t=8, n=2, h=4)
    valid = np.ones((3, 8), bool)
    valid[1, 5:] = False
    valid[2, 1:] = False
    dot_product_attention(q, k, v, jnp.asarray(valid), "cudnn")
    dot_product_attention(q, k, v, None, "cudnn")
    masked, unmasked = seen
    np.testing.assert_array_equal(np.asarray(masked["key_value_seq_lengths"]), [8, 5, 1])
    assert masked.get("query_seq_lengths") is None and masked["implementation"] == "cudnn"
    assert masked["scale"] == pytest.approx(0.5)
    assert unmasked.get("key_value_seq_lengths") is None and unmasked.get("query_seq_lengths") is None


@pytest.mark.skipif(jax.default_backend() != "gpu", reason="cuDNN attention needs a GPU")
def test_cudnn_right_padding_matches_xla():
    q, k, v = _qkv(jax.random.key(2), b=2, t=64, n=4, h=64, dtype=jnp.bfloat16)
    valid = np.ones((2, 64), bool)
    valid[1, 40:] = False
    valid = jnp.asarray(valid)
    vm = np.asarray(valid)
    ref = dot_product_attention(q, k, v, valid, "xla").astype(jnp.float32)
    out = dot_product_attention(q, k, v, valid, "cudnn").astype(jnp.float32)
    # bf16 outputs: one bf16 ulp at |x| ~ 4-8 is 0.03, so the bound is relative as well as absolute
    np.testing.assert_allclose(np.asarray(out)[vm], np.asarray(ref)[vm], rtol=1e-2, atol=3e-2)
    # pad query rows attend over the valid keys: the unmasked attention of those rows over the first 40 keys
    pad_ref = dot_product_attention(q[1:, 40:], k[1:, :40], v[1:, :40], None, "xla").astype(jnp.float32)
    np.testing.assert_allclose(np.asarray(out)[1, 40:], np.asarray(pad_ref)[0], rtol=1e-2, atol=3e-2)

    def loss(impl):  # over the valid rows only, as the model's losses read them
        def f(q, k, v):
            out = dot_product_attention(q, k, v, valid, impl).astype(jnp.float32)
            return jnp.sum(jnp.where(valid[:, :, None, None], out, 0) ** 2)
        return f
    g_ref = jax.grad(loss("xla"), argnums=(0, 1, 2))(q, k, v)
    g = jax.grad(loss("cudnn"), argnums=(0, 1, 2))(q, k, v)
    for a, b in zip(g, g_ref):
        a, b = np.asarray(a, np.float32), np.asarray(b, np.float32)
        assert np.abs(a - b).max() <= 3e-2 * max(1.0, np.abs(b).max())
