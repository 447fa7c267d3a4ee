"""LFQ index math (MSB first, +-1 codes, round trips) and the commitment/entropy losses."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dynin_jax.tokenizers.vision import lfq


def test_codebook_and_power_vals_are_msb_first():
    cb = lfq.codebook(3)
    assert cb.shape == (8, 3) and cb.dtype == np.float32
    assert cb[0].tolist() == [-1, -1, -1] and cb[1].tolist() == [-1, -1, 1] and cb[4].tolist() == [1, -1, -1]
    assert lfq.power_vals(13).tolist() == [4096, 2048, 1024, 512, 256, 128, 64, 32, 16, 8, 4, 2, 1]
    # every row is the binary expansion of its index (hand-written, independent of the code)
    for i, row in enumerate(lfq.codebook(4)):
        assert "".join("1" if v > 0 else "0" for v in row) == format(i, "04b")


def test_sign_convention_and_indices():
    z = jnp.array([[0.3, -0.2, 0.0, 5.0], [-1e-6, 1e-6, -3.0, -0.1]])
    q, idx = lfq.quantize(z)
    assert q.tolist() == [[1, -1, -1, 1], [-1, 1, -1, -1]]  # 0 -> -1 (upstream: z > 0 is +1)
    assert idx.tolist() == [0b1001, 0b0100]
    assert idx.dtype == jnp.int32


def test_round_trips_all_codes():
    for bits in (1, 5, 13):
        idx = jnp.arange(2 ** bits)
        b = lfq.index_to_bits(idx, bits)
        assert jnp.array_equal(lfq.bits_to_index(b), idx)
        codes = lfq.index_to_codes(idx, bits)
        assert set(np.unique(np.asarray(codes)).tolist()) == {-1.0, 1.0}
        assert jnp.array_equal(lfq.codes_to_index(codes), idx)
        assert np.array_equal(np.asarray(codes), lfq.codebook(bits))


def test_straight_through_gradient_is_identity():
    z = jnp.array([0.4, -0.7, 0.1])
    g = jax.grad(lambda v: jnp.sum(lfq.quantize(v)[0] * jnp.array([1.0, 2.0, 3.0])))(z)
    assert g.tolist() == [1.0, 2.0, 3.0]


def test_bits_out_of_range():
    with pytest.raises(ValueError, match="bits=0"):
        lfq.codebook(0)
    with pytest.raises(ValueError, match="bits=25"):
        lfq.index_to_bits(jnp.zeros(3, jnp.int32), 25)


def _np_entropy(p):
    p = p[p > 0]
    return float(-(p * np.log(p)).sum())


def test_losses_match_a_numpy_reference():
    rng = np.random.default_rng(0)
    z = rng.normal(size=(2, 3, 3, 4)).astype(np.float32)
    flat = z.reshape(-1, 4)
    commit = np.mean((flat - np.where(flat > 0, 1, -1)) ** 2)
    # per-token code distribution: softmax over the 16 codes of -||z - c||^2
    cb = np.array(list(itertools.product([-1, 1], repeat=4)), np.float64)
    logits = -((flat[:, None, :] - cb[None]) ** 2).sum(-1)
    p = np.exp(logits - logits.max(1, keepdims=True))
    p /= p.sum(1, keepdims=True)
    sample_h = np.mean([_np_entropy(r) for r in p]) / 4
    batch_h_code = _np_entropy(p.mean(0)) / 4
    p1 = 1 / (1 + np.exp(-4 * flat))
    m = p1.mean(0)
    batch_h_bits = sum(_np_entropy(np.array([a, 1 - a])) for a in m) / 4
    for mode, batch_h in (("bits", batch_h_bits), ("codebook", batch_h_code)):
        out = lfq.lfq_losses(jnp.asarray(z), entropy_mode=mode)
        np.testing.assert_allclose(float(out["commit"]), commit, rtol=1e-5)
        np.testing.assert_allclose(float(out["sample_entropy"]), sample_h, rtol=1e-4)
        np.testing.assert_allclose(float(out["batch_entropy"]), batch_h, rtol=1e-4)
        np.testing.assert_allclose(float(out["entropy"]), sample_h - batch_h, rtol=1e-4, atol=1e-6)


def test_codebook_usage():
    out = lfq.codebook_usage(np.array([0, 0, 1, 1, 2, 2, 3, 3]), bits=3)
    assert out["usage"] == 0.5
    np.testing.assert_allclose(out["perplexity"], 4.0)
    with pytest.raises(ValueError, match="outside"):
        lfq.codebook_usage(np.array([8]), bits=3)
