"""RoPE and RMSNorm against numpy (upstream numerics: fp32 statistics, cast, then weight)."""

import jax
import jax.numpy as jnp
import ml_dtypes
import numpy as np

from dynin_jax.model.layers import apply_rope, rms_norm, rope_cos_sin, rotate_half
from llada_numpy_ref import np_rms_norm, np_rope

THETA = 500000.0


def test_rope_matches_numpy_at_a_few_positions():
    h = 128
    positions = np.array([[0, 1, 7, 100, 2047, 4095]], np.int32)
    x = np.random.default_rng(0).standard_normal((1, positions.shape[1], 2, h)).astype(np.float32)
    cos, sin = rope_cos_sin(jnp.asarray(positions), h, THETA)
    out = np.asarray(apply_rope(jnp.asarray(x), cos, sin))
    ref = np_rope(x.astype(np.float64), positions, THETA)
    np.testing.assert_allclose(out, ref, atol=2e-5)
    np.testing.assert_array_equal(out[0, 0], x[0, 0])  # position 0 is the identity
    np.testing.assert_allclose(np.linalg.norm(out, axis=-1), np.linalg.norm(x, axis=-1), rtol=1e-5)


def test_rope_frequencies_and_half_split():
    h = 8
    cos, sin = rope_cos_sin(jnp.array([[3]]), h, THETA)
    inv = np.array([THETA ** (-j / h) for j in (0, 2, 4, 6)])
    angle = 3 * np.concatenate([inv, inv])
    np.testing.assert_allclose(np.asarray(cos)[0, 0], np.cos(angle), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(sin)[0, 0], np.sin(angle), rtol=1e-6)
    x = jnp.arange(8.0)
    np.testing.assert_array_equal(np.asarray(rotate_half(x)), [-4, -5, -6, -7, 0, 1, 2, 3])


def test_rope_bf16_input_rotates_in_fp32():
    h = 64
    pos = jnp.array([[1000, 3000]], jnp.int32)
    x = jax.random.normal(jax.random.key(0), (1, 2, 1, h), jnp.bfloat16)
    cos, sin = rope_cos_sin(pos, h, THETA)
    out = apply_rope(x, cos, sin)
    assert out.dtype == jnp.bfloat16
    ref = np_rope(np.asarray(x, np.float64), np.asarray(pos), THETA).astype(ml_dtypes.bfloat16)
    # one bf16 rounding of the fp32 result: equal up to 1 ulp
    np.testing.assert_allclose(np.asarray(out, np.float32), ref.astype(np.float32), rtol=2 ** -7, atol=1e-6)


def test_rms_norm_fp32():
    x = np.random.default_rng(1).standard_normal((2, 3, 16)).astype(np.float32) * 5
    w = np.random.default_rng(2).standard_normal(16).astype(np.float32)
    out = np.asarray(rms_norm(jnp.asarray(x), jnp.asarray(w), 1e-5))
    np.testing.assert_allclose(out, np_rms_norm(x.astype(np.float64), w, 1e-5), rtol=1e-5, atol=1e-6)


def test_rms_norm_bf16_normalises_in_fp32_casts_then_multiplies():
    bf16 = ml_dtypes.bfloat16
    rng = np.random.default_rng(3)
    x = (rng.standard_normal((4, 256)) * 3).astype(bf16)
    w = (1 + rng.standard_normal(256)).astype(bf16)
    out = rms_norm(jnp.asarray(x), jnp.asarray(w), 1e-5)
    assert out.dtype == jnp.bfloat16
    x32 = x.astype(np.float32)
    normed = (x32 / np.sqrt(np.mean(x32 * x32, -1, keepdims=True) + 1e-5)).astype(bf16)
    expected = (normed.astype(np.float32) * w.astype(np.float32)).astype(bf16)
    np.testing.assert_array_equal(np.asarray(out).view(np.uint16), expected.view(np.uint16))
    # the other order (multiply in fp32, cast once) differs somewhere: the test tells them apart
    fused = (x32 / np.sqrt(np.mean(x32 * x32, -1, keepdims=True) + 1e-5) * w.astype(np.float32)).astype(bf16)
    assert (fused.view(np.uint16) != expected.view(np.uint16)).any()
