"""Lookup-free quantization (MAGViT-v2 LFQ): each latent channel is one bit of the code.

A latent z: float[..., K] quantizes to codes sign(z) in {-1, +1}^K (z > 0 -> +1, else -1, as
upstream). Channel 0 is the most significant bit: index = sum_k bit_k * 2^(K-1-k). Codebook entry i
is bits(i, MSB first) * 2 - 1, the upstream `quantize.embedding` buffer.

Training losses follow upstream's LFQuantizer: a commitment term pulling z to its code, and an
entropy term = per-sample entropy (low: confident codes) minus batch entropy (high: all codes used).
The per-sample code distribution softmax(-||z - c||^2) factorizes into per-bit sigmoids(4 z_k), so
its entropy is the sum of per-bit entropies; the batch-mean distribution does not factorize and is
taken either per bit (upstream, cheap) or over the whole codebook (MAGViT-v2 paper).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

MAX_BITS = 24  # indices stay exact in int32 and float32


def _check_bits(bits: int) -> int:
    bits = int(bits)
    if not 1 <= bits <= MAX_BITS:
        raise ValueError(f"LFQ bits={bits} must be in [1, {MAX_BITS}]")
    return bits


def power_vals(bits: int) -> np.ndarray:
    """int64[K]: 2^(K-1), ..., 2, 1 (upstream `quantize.power_vals`)."""
    return 2 ** np.arange(_check_bits(bits) - 1, -1, -1, dtype=np.int64)


def codebook(bits: int) -> np.ndarray:
    """float32[2^K, K]: entry i = bits of i, MSB first, mapped to {-1, +1} (`quantize.embedding`)."""
    idx = np.arange(2 ** _check_bits(bits), dtype=np.int64)
    return (((idx[:, None] >> np.arange(bits - 1, -1, -1)) & 1) * 2 - 1).astype(np.float32)


def codes_to_index(codes):
    """codes: float[..., K] (sign taken: > 0 is bit 1) -> int32[...] indices, channel 0 = MSB."""
    k = codes.shape[-1]
    _check_bits(k)
    weights = jnp.asarray(power_vals(k).astype(np.int32))
    return jnp.sum((codes > 0).astype(jnp.int32) * weights, axis=-1)


def index_to_bits(index, bits: int):
    """index: int[...] -> int32[..., K] bits, MSB first."""
    shifts = jnp.arange(_check_bits(bits) - 1, -1, -1, dtype=jnp.int32)
    return (jnp.asarray(index, jnp.int32)[..., None] >> shifts) & 1


def bits_to_index(bits_arr):
    """bits: int[..., K] in {0, 1} -> int32[...]."""
    return codes_to_index(jnp.asarray(bits_arr) * 2 - 1)


def index_to_codes(index, bits: int, dtype=jnp.float32):
    """index: int[...] -> dtype[..., K] in {-1, +1}."""
    return (index_to_bits(index, bits) * 2 - 1).astype(dtype)


def quantize(z):
    """z: float[..., K] -> (codes float[..., K] in {-1,+1}, with a straight-through gradient;
    indices int32[...])."""
    hard = jnp.where(z > 0, 1.0, -1.0).astype(z.dtype)
    q = z + jax.lax.stop_gradient(hard - z)
    return q, codes_to_index(hard)


def _binary_entropy_from_logit(logit):
    """Entropy (nats) of a Bernoulli with p = sigmoid(logit), stable for large |logit|."""
    p = jax.nn.sigmoid(logit)
    return jax.nn.softplus(logit) - p * logit


def lfq_losses(z, *, entropy_mode: str = "bits", max_entropy_tokens: int = 4096,
               temperature: float = 1.0):
    """z: float[..., K] pre-quantization latents. Returns dict of scalars (float32):

      commit: mean (z - sign(z))^2, gradient into z only.
      sample_entropy: mean per-token code entropy / K (nats per bit; low = confident).
      batch_entropy: entropy of the batch-mean code distribution / K (high = codes spread).
      entropy: sample_entropy - batch_entropy (minimize).

    `entropy_mode` "bits" takes the batch distribution per bit (upstream); "codebook" over all 2^K
    codes on at most `max_entropy_tokens` tokens (strided subset) to bound the [N, 2^K] matrix.
    """
    if entropy_mode not in ("bits", "codebook"):
        raise ValueError(f"entropy_mode={entropy_mode!r}; expected 'bits' or 'codebook'")
    k = z.shape[-1]
    zf = z.reshape(-1, k).astype(jnp.float32)
    hard = jnp.where(zf > 0, 1.0, -1.0)
    commit = jnp.mean((zf - jax.lax.stop_gradient(hard)) ** 2)
    # logit of bit = 1 under softmax(-(z - c)^2 / T) over c in {-1, +1}: 4 z / T
    logit = 4.0 * zf / temperature
    sample_entropy = jnp.mean(jnp.sum(_binary_entropy_from_logit(logit), -1)) / k
    if entropy_mode == "bits":
        p1 = jnp.mean(jax.nn.sigmoid(logit), 0)
        pm = jnp.stack([p1, 1.0 - p1], -1)
        batch_entropy = -jnp.sum(pm * jnp.log(jnp.clip(pm, 1e-12))) / k
    else:
        _check_bits(k)
        if k > 16:
            raise ValueError(f"entropy_mode='codebook' with {k} bits needs a [N, 2^{k}] matrix; "
                             "use entropy_mode='bits'")
        stride = max(1, -(-zf.shape[0] // max_entropy_tokens))
        sub = zf[::stride]
        code_logits = 2.0 * sub @ jnp.asarray(codebook(k)).T / temperature  # [N', 2^K]
        pm = jnp.mean(jax.nn.softmax(code_logits, -1), 0)
        batch_entropy = -jnp.sum(pm * jnp.log(jnp.clip(pm, 1e-12))) / k
    return dict(commit=commit, sample_entropy=sample_entropy, batch_entropy=batch_entropy,
                entropy=sample_entropy - batch_entropy)


def codebook_usage(indices, bits: int) -> dict[str, float]:
    """indices: int[...] (codes, not global ids) -> fraction of the 2^K codes used and perplexity
    exp(H(empirical code distribution)) (= number of equally used codes)."""
    idx = np.asarray(indices).reshape(-1).astype(np.int64)
    n_codes = 2 ** _check_bits(bits)
    if idx.size == 0:
        return {"usage": 0.0, "perplexity": 0.0}
    if idx.min() < 0 or idx.max() >= n_codes:
        raise ValueError(f"code indices outside [0, {n_codes})")
    counts = np.bincount(idx, minlength=n_codes).astype(np.float64)
    p = counts[counts > 0] / idx.size
    return {"usage": float((counts > 0).mean()), "perplexity": float(np.exp(-(p * np.log(p)).sum()))}
