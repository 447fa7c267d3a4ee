"""Bidirectional multi-head attention with padding (SPEC §1): pads are excluded as keys and queries."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from dynin_jax.model.cache_attention import CacheAttentionBlocks, cache_attention


def dot_product_attention(q_btnh: jax.Array, k_bsnh: jax.Array, v_bsnh: jax.Array,
                          valid_mask_bl: jax.Array | None, impl: str = "xla") -> jax.Array:
    """Non-causal softmax attention, scale 1/sqrt(H).

    Args:
      q_btnh: [B, T, N, H] queries (RoPE applied); k_bsnh, v_bsnh: [B, S, N, H].
      valid_mask_bl: bool[B, L] (T == S == L) with True on real tokens, or None (all valid).
      impl: "xla": any mask; pad keys get no weight and pad query rows come out 0.
        "cudnn": GPU fused kernel, bf16/fp16 only. Padding is passed as key sequence lengths
        (`valid_mask.sum(-1)`), so the valid tokens of each row MUST be a left-aligned prefix
        (right padding); a mask with holes is silently treated as its count. Pad query rows are
        attended over the valid keys like any other row (not zeroed: no valid row reads them, and
        masking the queries as well made padded steps slower).

    Returns:
      [B, T, N, H] in the dtype of q.
    """
    h = q_btnh.shape[-1]
    scale = 1.0 / float(np.sqrt(h))
    if impl == "cudnn":
        lengths = None
        if valid_mask_bl is not None:
            lengths = jnp.sum(valid_mask_bl, axis=-1, dtype=jnp.int32)
        return jax.nn.dot_product_attention(q_btnh, k_bsnh, v_bsnh, scale=scale, key_value_seq_lengths=lengths,
                                            implementation="cudnn")
    if impl != "xla":
        raise ValueError(f"attention impl={impl!r} must be 'xla' or 'cudnn'")
    # A key mask [B,1,1,S] plus zeroed pad query rows equals the upstream outer-product mask
    # m[:, None] & m[None, :] on every valid row, without materialising [B, 1, T, S].
    out = attention_over_keys(q_btnh, k_bsnh, v_bsnh, valid_mask_bl, "xla")
    if valid_mask_bl is None:
        return out
    return jnp.where(valid_mask_bl.astype(bool)[:, :, None, None], out, jnp.zeros((), out.dtype))


def attention_over_keys(q_brnh: jax.Array, k_bsnh: jax.Array, v_bsnh: jax.Array, key_valid_bs: jax.Array | None,
                        impl: str = "xla") -> jax.Array:
    """R queries (any subset of rows, all computed as real) attend to S keys; non-causal, scale 1/sqrt(H).

    key_valid_bs: bool[B, S] (True = real key) or None. For "cudnn" the real keys must be a left-aligned
    prefix (they are passed as sequence lengths). Returns [B, R, N, H] in the dtype of q; a row of
    `dot_product_attention` over the same keys equals the same row here.
    """
    scale = 1.0 / float(np.sqrt(q_brnh.shape[-1]))
    if impl == "cudnn":
        lengths = None if key_valid_bs is None else jnp.sum(key_valid_bs, axis=-1, dtype=jnp.int32)
        return jax.nn.dot_product_attention(q_brnh, k_bsnh, v_bsnh, scale=scale, key_value_seq_lengths=lengths,
                                            implementation="cudnn")
    if impl != "xla":
        raise ValueError(f"attention impl={impl!r} must be 'xla' or 'cudnn'")
    mask = None if key_valid_bs is None else key_valid_bs.astype(bool)[:, None, None, :]
    return jax.nn.dot_product_attention(q_brnh, k_bsnh, v_bsnh, scale=scale, mask=mask, implementation="xla")


def attention_with_context(q_btnh: jax.Array, k_btnh: jax.Array, v_btnh: jax.Array, valid_bt: jax.Array | None,
                           k_ctx_bcnh: jax.Array, v_ctx_bcnh: jax.Array, valid_ctx_bc: jax.Array | None,
                           impl: str = "xla") -> jax.Array:
    """T queries attend to C cached context keys plus their own T keys (non-causal, scale 1/sqrt(H)).

    Key order does not matter (softmax over a set; RoPE is already in k), so the result equals the
    rows of a full-sequence attention whose keys are the same C + T positions.

    Args:
      q_btnh, k_btnh, v_btnh: [B, T, N, H] of the recomputed positions (RoPE applied to q, k).
      valid_bt: bool[B, T] or None (all real); invalid query rows come out 0.
      k_ctx_bcnh, v_ctx_bcnh: [B, C, N, H] cached keys/values (the KVCache layout); valid_ctx_bc: bool[B, C]
        or None.
      impl: "xla" (a two-part softmax that never concatenates the C cached keys) or "cudnn" (keys
        concatenated; with masks, a full-size [B, 1, T, C+T] boolean mask).

    Returns:
      [B, T, N, H] in the dtype of q.
    """
    if impl not in ("xla", "cudnn"):
        raise ValueError(f"attention impl={impl!r} must be 'xla' or 'cudnn'")
    b, t, n, h = q_btnh.shape
    if (k_ctx_bcnh.ndim != 4 or (k_ctx_bcnh.shape[0], k_ctx_bcnh.shape[2], k_ctx_bcnh.shape[3]) != (b, n, h)
            or v_ctx_bcnh.shape != k_ctx_bcnh.shape):
        raise ValueError(f"context keys {k_ctx_bcnh.shape} / values {v_ctx_bcnh.shape} do not match queries "
                         f"{q_btnh.shape} (need [B={b}, C, N={n}, H={h}])")
    c = k_ctx_bcnh.shape[1]
    scale = 1.0 / float(np.sqrt(q_btnh.shape[-1]))
    q_valid = None if valid_bt is None else valid_bt.astype(bool)
    c_valid = None if valid_ctx_bc is None else valid_ctx_bc.astype(bool)
    if impl == "xla":
        out = _two_part_attention(q_btnh, k_ctx_bcnh, v_ctx_bcnh, c_valid, k_btnh, v_btnh, q_valid, scale)
    else:
        keys = jnp.concatenate([k_ctx_bcnh.astype(k_btnh.dtype), k_btnh], axis=1)
        values = jnp.concatenate([v_ctx_bcnh.astype(v_btnh.dtype), v_btnh], axis=1)
        if q_valid is None and c_valid is None:
            return jax.nn.dot_product_attention(q_btnh, keys, values, scale=scale, implementation="cudnn")
        key_valid = jnp.concatenate([jnp.ones((b, c), bool) if c_valid is None else c_valid,
                                     jnp.ones((b, t), bool) if q_valid is None else q_valid], axis=1)
        # jax-ml/jax#28974: cuDNN wants a full-size mask
        mask = jnp.broadcast_to(key_valid[:, None, None, :], (b, 1, t, c + t))
        out = jax.nn.dot_product_attention(q_btnh, keys, values, scale=scale, mask=mask, implementation="cudnn")
    if q_valid is None:
        return out
    return jnp.where(q_valid[:, :, None, None], out, jnp.zeros((), out.dtype))


def _two_part_attention(q, k_a, v_a, valid_a, k_b, v_b, valid_b, scale):
    """softmax over the union of two key sets without concatenating them (the cached part is large
    and read once): shared max, summed numerators and denominators; fp32 logits and softmax.
    k_a, v_a: [B, C, N, H] (cache layout); k_b, v_b: [B, T, N, H]."""
    def logits(spec, k, valid):
        x = jnp.einsum(spec, q, k.astype(q.dtype), preferred_element_type=jnp.float32) * scale
        return x if valid is None else jnp.where(valid[:, None, None, :], x, -jnp.inf)

    la, lb = logits("btnh,bsnh->bnts", k_a, valid_a), logits("btnh,bsnh->bnts", k_b, valid_b)
    m = jnp.maximum(jnp.max(la, axis=-1, keepdims=True), jnp.max(lb, axis=-1, keepdims=True))
    m = jnp.where(jnp.isfinite(m), m, 0.0)  # a row with no valid key: output 0, not NaN
    pa, pb = jnp.exp(la - m), jnp.exp(lb - m)
    den = jnp.sum(pa, axis=-1, keepdims=True) + jnp.sum(pb, axis=-1, keepdims=True)
    den = jnp.where(den > 0, den, 1.0)
    dt = v_b.dtype
    out = (jnp.einsum("bnts,bsnh->btnh", (pa / den).astype(dt), v_a.astype(dt), preferred_element_type=jnp.float32)
           + jnp.einsum("bnts,bsnh->btnh", (pb / den).astype(dt), v_b, preferred_element_type=jnp.float32))
    return out.astype(q.dtype)


def is_pallas(impl: str) -> bool:
    """Whether an attention impl string names the Pallas cache kernel ("pallas" or "pallas:<blocks>")."""
    return impl == "pallas" or impl.startswith("pallas:")


def pallas_blocks(impl: str):
    """The tiling an impl string "pallas" / "pallas:<blocks>" names -> CacheAttentionBlocks (ValueError if bad)."""
    if not is_pallas(impl):
        raise ValueError(f"attention impl={impl!r} is not 'pallas' or 'pallas:<blocks>'")
    return CacheAttentionBlocks.parse(impl[len("pallas:"):]) if impl != "pallas" else CacheAttentionBlocks()


def attention_over_layer_cache(q_btnh: jax.Array, k_all: jax.Array, v_all: jax.Array, index,
                               key_valid_bs: jax.Array | None, impl: str = "xla") -> jax.Array:
    """`attention_over_cache` over layer `index` (int or traced int32) of a whole cache [L, B, S, N, H].
    The Pallas kernel reads the layer in place; the others take the layer's slice first."""
    if is_pallas(impl):
        valid = None if key_valid_bs is None else key_valid_bs.astype(bool)
        return cache_attention(q_btnh, k_all, v_all, valid, layer=index, blocks=pallas_blocks(impl))
    k_l = jax.lax.dynamic_index_in_dim(k_all, index, keepdims=False)
    v_l = jax.lax.dynamic_index_in_dim(v_all, index, keepdims=False)
    return attention_over_cache(q_btnh, k_l, v_l, key_valid_bs, impl)


def attention_over_cache(q_btnh: jax.Array, k_bsnh: jax.Array, v_bsnh: jax.Array, key_valid_bs: jax.Array | None,
                         impl: str = "xla") -> jax.Array:
    """T queries attend to the S rows of a cache in its own layout (non-causal, scale 1/sqrt(H)).

    q_btnh: [B, T, N, H]; k_bsnh, v_bsnh: [B, S, N, H] (KVCache layout, the queries' own keys already
    written into their rows); key_valid_bs: bool[B, S] or None. One softmax over all keys.
    impl: "xla" (any mask), "cudnn" (GPU flash attention, BTNH; the valid keys must be a left-aligned
    prefix: they are passed as sequence lengths), or "pallas" / "pallas:<blocks>" (`cache_attention`:
    one Pallas kernel, any mask; blocks as `CacheAttentionBlocks.parse`, e.g. "pallas:64x2").
    Returns [B, T, N, H] in the dtype of q.
    """
    scale = 1.0 / float(np.sqrt(q_btnh.shape[-1]))
    valid = None if key_valid_bs is None else key_valid_bs.astype(bool)
    if is_pallas(impl):
        return attention_over_layer_cache(q_btnh, k_bsnh[None], v_bsnh[None], 0, valid, impl)
    if impl == "cudnn":  # a private jax module, imported here so that only this path depends on its location
        from jax._src.cudnn.fused_attention_stablehlo import MaskType
        from jax._src.cudnn.fused_attention_stablehlo import dot_product_attention as cudnn_attention
        b, t = q_btnh.shape[:2]
        kv_len = (jnp.full((b,), k_bsnh.shape[1], jnp.int32) if valid is None
                  else jnp.sum(valid, axis=-1, dtype=jnp.int32))
        return cudnn_attention(q_btnh, k_bsnh.astype(q_btnh.dtype), v_bsnh.astype(q_btnh.dtype), None, None,
                               jnp.full((b,), t, jnp.int32), kv_len, scale=scale, mask_type=MaskType.PADDING,
                               qkv_layout="BTNH")
    if impl != "xla":
        raise ValueError(f"attention impl={impl!r} must be 'xla', 'cudnn' or 'pallas[:blocks]'")
    x = jnp.einsum("btnh,bsnh->bnts", q_btnh, k_bsnh.astype(q_btnh.dtype), preferred_element_type=jnp.float32) * scale
    if valid is not None:
        x = jnp.where(valid[:, None, None, :], x, -jnp.inf)
    m = jnp.max(x, axis=-1, keepdims=True)
    p = jnp.exp(x - jnp.where(jnp.isfinite(m), m, 0.0))
    den = jnp.sum(p, axis=-1, keepdims=True)
    p = (p / jnp.where(den > 0, den, 1.0)).astype(v_bsnh.dtype)
    return jnp.einsum("bnts,bsnh->btnh", p, v_bsnh, preferred_element_type=jnp.float32).astype(q_btnh.dtype)
