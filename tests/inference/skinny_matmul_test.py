"""benchmarks/skinny_matmul.py: the few-row Pallas GEMM (interpreted on CPU) against numpy."""

import numpy as np
import pytest
import jax.numpy as jnp

from benchmarks.skinny_matmul import SkinnyBlocks, skinny_matmul


@pytest.mark.parametrize("lead,k,n,blocks", [
    ((1, 35), 64, 64, SkinnyBlocks(16, 32)),            # the decode step's 35 rows, padded to 64 inside
    ((3,), 128, 96, SkinnyBlocks(32, 32, 2)),           # split-K partials summed; N not a power of two
    ((2, 2, 5), 32, 16, SkinnyBlocks(16, 16, 2, 2, 2)),
])
def test_matches_numpy_f32(lead, k, n, blocks):
    rng = np.random.default_rng(k + n)
    x = rng.normal(size=lead + (k,)).astype(np.float32)
    w = rng.normal(size=(k, n)).astype(np.float32)
    got = skinny_matmul(jnp.asarray(x), jnp.asarray(w), blocks)
    assert got.shape == lead + (n,) and got.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(got), x.astype(np.float64) @ w, rtol=1e-4, atol=1e-4)


def test_bf16_accumulates_in_f32():
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(35, 256)), jnp.bfloat16)
    w = jnp.asarray(rng.normal(size=(256, 32)), jnp.bfloat16)
    got = skinny_matmul(x, w, SkinnyBlocks(32, 64, 2))
    want = np.asarray(x, np.float64) @ np.asarray(w, np.float64)
    assert got.dtype == jnp.bfloat16
    # one bf16 rounding of the output (|y| ~ 16): f32 accumulation, not bf16 partial sums
    np.testing.assert_allclose(np.asarray(got, np.float64), want, rtol=8e-3, atol=0.07)


def test_bad_tilings_and_shapes_are_named():
    x, w = jnp.zeros((4, 64)), jnp.zeros((64, 48))
    with pytest.raises(ValueError, match="does not tile by block_n=32"):
        skinny_matmul(x, w, SkinnyBlocks(32, 32))
    with pytest.raises(ValueError, match="block_k=24 must be a power of two"):
        skinny_matmul(x, jnp.zeros((64, 32)), SkinnyBlocks(32, 24))
    with pytest.raises(ValueError, match=r"w must be \[K=64, N\], got \(32, 32\)"):
        skinny_matmul(x, jnp.zeros((32, 32)), SkinnyBlocks(32, 32))


def test_parse_round_trips_and_rejects():
    b = SkinnyBlocks.parse("64x128x2")
    assert b == SkinnyBlocks(64, 128, 2, 4, 3) and SkinnyBlocks.parse(b.tag()) == b
    for bad in ("", "64xx2", "0x128", "1x2x3x4x5x6", "a"):
        with pytest.raises(ValueError, match=r"expected 'block_n \[x block_k"):
            SkinnyBlocks.parse(bad)
