"""Target-only corruption for masked-diffusion training (SPEC §4, paper §3.3).

Per example b: rho_b = (1 - eps) u + eps, u ~ U(0, 1). Only the layout's target span is corrupted:
- text / vision targets: i.i.d. Bernoulli(rho_b) per position, and if nothing got masked one uniformly
  random target position is masked (every example supervises at least one token);
- action targets: one contiguous block of n_b = clip(round(rho_b L_A), 1, L_A) positions over the
  time-major chunk, start uniform in [0, L_A - n_b] (round half to even, as jnp.round).

All functions are jittable with the layout static: `jax.jit(corrupt, static_argnums=(2, 3))`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from dynin_jax.objectives.layouts import LayoutSpec
from dynin_jax.tokens import Modality

DEFAULT_EPS = 1e-3


class Corrupted(NamedTuple):
    """tokens: int32[B, L] with [MASK] at masked targets; loss_mask: bool[B, L]; rho: float32[B]."""

    tokens: Int[Array, "b l"]
    loss_mask: Bool[Array, "b l"]
    rho: Float[Array, " b"]


def sample_rho(key: Array, batch: int, eps: float = DEFAULT_EPS) -> Float[Array, " b"]:
    """rho_b = (1 - eps) u + eps, u ~ U(0, 1): float32[batch]."""
    u = jax.random.uniform(key, (batch,), jnp.float32)
    return (1.0 - eps) * u + eps


def iid_mask(key: Array, rho: Float[Array, " b"], length: int) -> Bool[Array, "b t"]:
    """Bernoulli(rho_b) per position, at least one True per row: bool[B, length]."""
    k_bern, k_one = jax.random.split(key)
    batch = rho.shape[0]
    mask = jax.random.uniform(k_bern, (batch, length)) < rho[:, None]
    forced = jax.random.randint(k_one, (batch,), 0, length)
    none = ~jnp.any(mask, axis=1)
    return mask | (none[:, None] & (jnp.arange(length)[None, :] == forced[:, None]))


def block_mask(key: Array, rho: Float[Array, " b"], length: int) -> Bool[Array, "b t"]:
    """One contiguous run of clip(round(rho_b length), 1, length) Trues per row: bool[B, length]."""
    batch = rho.shape[0]
    n = jnp.clip(jnp.round(rho * length).astype(jnp.int32), 1, length)
    start = jax.random.randint(key, (batch,), 0, length - n + 1)  # maxval exclusive
    pos = jnp.arange(length)[None, :]
    return (pos >= start[:, None]) & (pos < (start + n)[:, None])


def target_mask(key: Array, rho: Float[Array, " b"], layout: LayoutSpec) -> Bool[Array, "b t"]:
    """Masked positions inside the target span (block masking for action targets): bool[B, T]."""
    if layout.target.modality == Modality.ACTION:
        return block_mask(key, rho, layout.target.length)
    return iid_mask(key, rho, layout.target.length)


def corrupt(key: Array, tokens: Int[Array, "b l"], layout: LayoutSpec, mask_id: int, *,
            eps: float = DEFAULT_EPS, rho: Float[Array, " b"] | None = None) -> Corrupted:
    """Corrupt the target span of clean `tokens: int32[B, L]` (L = layout.length).

    rho: optional float32[B] mask rates (tests, fixed-rate evaluation); sampled when None.
    """
    if tokens.ndim != 2 or tokens.shape[1] != layout.length:
        raise ValueError(f"corrupt: tokens shape {tokens.shape}, layout {layout.objective} expects "
                         f"[B, {layout.length}]")
    k_rho, k_mask = jax.random.split(key)
    batch = tokens.shape[0]
    if rho is None:
        rho = sample_rho(k_rho, batch, eps)
    rho = jnp.asarray(rho, jnp.float32)
    if rho.shape != (batch,):
        raise ValueError(f"corrupt: rho shape {rho.shape}, expected ({batch},)")
    m_bt = target_mask(k_mask, rho, layout)
    loss_mask = jnp.zeros(tokens.shape, jnp.bool_).at[:, layout.target_slice].set(m_bt)
    return Corrupted(jnp.where(loss_mask, jnp.int32(mask_id), tokens).astype(jnp.int32), loss_mask, rho)
