"""Bidirectional multi-head attention with padding (SPEC §1): pads are excluded as keys and queries."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def dot_product_attention(q_btnh: jax.Array, k_bsnh: jax.Array, v_bsnh: jax.Array,
                          valid_mask_bl: jax.Array | None, impl: str = "xla") -> jax.Array:
    """Non-causal softmax attention, scale 1/sqrt(H).

    Args:
      q_btnh: [B, T, N, H] queries (RoPE applied); k_bsnh, v_bsnh: [B, S, N, H].
      valid_mask_bl: bool[B, L] (T == S == L) with True on real tokens, or None (all valid).
      impl: "xla": any mask; pad keys get no weight and pad query rows come out 0.
        "cudnn": GPU fused kernel, bf16/fp16 only. Padding is passed as sequence lengths
        (`valid_mask.sum(-1)`), so the valid tokens of each row MUST be a left-aligned prefix
        (right padding); a mask with holes is silently treated as its count. Pad query rows are 0.

    Returns:
      [B, T, N, H] in the dtype of q.
    """
    h = q_btnh.shape[-1]
    scale = 1.0 / float(np.sqrt(h))
    if impl == "cudnn":
        lengths = None
        if valid_mask_bl is not None:
            lengths = jnp.sum(valid_mask_bl, axis=-1, dtype=jnp.int32)
        return jax.nn.dot_product_attention(
            q_btnh, k_bsnh, v_bsnh, scale=scale, query_seq_lengths=lengths,
            key_value_seq_lengths=lengths, implementation="cudnn")
    if impl != "xla":
        raise ValueError(f"attention impl={impl!r} must be 'xla' or 'cudnn'")
    if valid_mask_bl is None:
        return jax.nn.dot_product_attention(q_btnh, k_bsnh, v_bsnh, scale=scale, implementation="xla")
    valid = valid_mask_bl.astype(bool)
    # A key mask [B,1,1,S] plus zeroed pad query rows equals the upstream outer-product mask
    # m[:, None] & m[None, :] on every valid row, without materialising [B, 1, T, S].
    out = jax.nn.dot_product_attention(q_btnh, k_bsnh, v_bsnh, scale=scale,
                                       mask=valid[:, None, None, :], implementation="xla")
    return jnp.where(valid[:, :, None, None], out, jnp.zeros((), out.dtype))
