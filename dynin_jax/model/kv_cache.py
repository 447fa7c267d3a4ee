"""Per-layer keys/values of a set of sequence positions, for context reuse at decoding (SPEC §7).

The backbone is bidirectional, so there is no causal prefix: a cache holds the K/V of any fixed set
of context positions (before and after the target spans), and a later forward of the remaining
positions attends to the cached keys plus its own. Keys are stored after RoPE, so each cached row
carries its own position and the order of the rows is irrelevant.

    hidden, kv = forward_with_kv(graphdef, params, tokens)           # full sequence, [L, B, S, N, H]
    cache = take_positions(kv, context_idx)                           # keep the fixed context rows
    hidden_t, _ = forward_with_context(graphdef, params, tokens[:, target_idx], cache,
                                       positions=target_idx)
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


class KVCache(NamedTuple):
    """k, v: [L, B, S, N, H] (k after RoPE) in the compute dtype; valid: bool[B, S] or None (all real).

    Positions before heads, the order in which a layer's projections produce K/V: a full forward stores
    them without a transpose (a faster prefill, benchmarks/RESULTS.md issue 6), and
    the Pallas cache kernel of the cached steps reads one head's rows with a stride. (XLA's softmax over
    the cache, the path off the GPU, transposes the layer's keys and values to heads-first order.)
    """

    k: jax.Array
    v: jax.Array
    valid: jax.Array | None = None

    @property
    def length(self) -> int:
        return self.k.shape[2]

    def nbytes(self) -> int:
        return int(self.k.size * self.k.dtype.itemsize + self.v.size * self.v.dtype.itemsize)


def take_positions(cache: KVCache, positions) -> KVCache:
    """The rows of `cache` at `positions` (int[S'], static numpy or traced) -> KVCache over S' rows."""
    idx = jnp.asarray(np.asarray(positions) if not isinstance(positions, jax.Array) else positions,
                      jnp.int32)
    if idx.ndim != 1:
        raise ValueError(f"take_positions: positions must be 1-D, got shape {idx.shape}")
    valid = None if cache.valid is None else jnp.take(cache.valid, idx, axis=1)
    return KVCache(jnp.take(cache.k, idx, axis=2), jnp.take(cache.v, idx, axis=2), valid)


def empty_cache(n_layers: int, batch: int, length: int, n_heads: int, head_dim: int, dtype) -> KVCache:
    """Zeros [L, B, S, N, H] with every row valid (a placeholder of the right shapes)."""
    shape = (n_layers, batch, length, n_heads, head_dim)
    return KVCache(jnp.zeros(shape, dtype), jnp.zeros(shape, dtype), None)
