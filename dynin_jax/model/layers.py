"""Pure functions of one LLaDA block (SPEC §1, upstream_architecture.md §1.3).

Numerics follow `modeling_llada.py`: RMSNorm statistics in fp32, cast back, then times the weight;
RoPE in fp32 with NeoX half-split rotation; SwiGLU `ff_out(silu(ff_proj h) * up_proj h)`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.ad_checkpoint import checkpoint_name

from dynin_jax.model.attention import (attention_over_keys, attention_over_layer_cache, attention_with_context,
                                      dot_product_attention)
from dynin_jax.model.partitioning import constrain

# Per-layer parameter names, in the order of the block (also the keys of the per-layer dict).
LAYER_PARAMS = ("attn_norm", "q_proj", "k_proj", "v_proj", "attn_out", "ff_norm", "ff_proj", "up_proj",
                "ff_out")
# The decoding layout of the same weights (`transformer.fuse_projections`): qkv_proj = [q | k | v] on the
# output axis, gate_up_proj = [ff_proj | up_proj]; fewer, wider GEMMs for the few rows of a cached step.
FUSED_LAYER_PARAMS = ("attn_norm", "qkv_proj", "attn_out", "ff_norm", "gate_up_proj", "ff_out")


def rms_norm(x: jax.Array, weight: jax.Array, eps: float) -> jax.Array:
    """x: [..., D] in any dtype; weight: [D]. Returns x's dtype.

    Upstream order: normalise in fp32, cast back to x.dtype, THEN multiply by the weight (in x.dtype).
    """
    x32 = x.astype(jnp.float32)
    y = x32 * jax.lax.rsqrt(jnp.mean(jnp.square(x32), axis=-1, keepdims=True) + eps)
    return y.astype(x.dtype) * weight.astype(x.dtype)


def rope_cos_sin(positions_bl: jax.Array, head_dim: int, theta: float) -> tuple[jax.Array, jax.Array]:
    """positions: int[B, L] -> (cos, sin), each fp32[B, L, H] with emb = concat(freqs, freqs)."""
    # inv_freq = 1/theta^(arange(0,H,2)/H), computed on the host in float64 and rounded once to fp32:
    # device pow kernels differ by an ulp across backends, which at position 4000 is ~2e-4 rad.
    inv_freq = (1.0 / theta ** (np.arange(0, head_dim, 2, dtype=np.float64) / head_dim)).astype(np.float32)
    freqs = positions_bl.astype(jnp.float32)[..., None] * inv_freq  # [B, L, H/2]
    emb = jnp.concatenate([freqs, freqs], axis=-1)
    return jnp.cos(emb), jnp.sin(emb)


def rotate_half(x: jax.Array) -> jax.Array:
    """NeoX half split: concat(-x2, x1) over the last axis."""
    x1, x2 = jnp.split(x, 2, axis=-1)
    return jnp.concatenate([-x2, x1], axis=-1)


def apply_rope(x_btnh: jax.Array, cos_blh: jax.Array, sin_blh: jax.Array) -> jax.Array:
    """x: [B, L, N, H]; cos/sin: fp32[B, L, H]. Rotates in fp32, returns x's dtype."""
    x32 = x_btnh.astype(jnp.float32)
    cos, sin = cos_blh[:, :, None, :], sin_blh[:, :, None, :]
    return (x32 * cos + rotate_half(x32) * sin).astype(x_btnh.dtype)


def _dense(x: jax.Array, w: jax.Array, name: str) -> jax.Array:
    return checkpoint_name(jnp.einsum("btd,df->btf", x, w.astype(x.dtype)), name)


def attention_inputs(x_btd: jax.Array, layer: dict[str, jax.Array], cos_blh: jax.Array, sin_blh: jax.Array,
                     *, n_heads: int, head_dim: int, eps: float) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Pre-norm and q/k/v projections of one block: (q, k, v), each [B, T, N, H] in x's dtype, with RoPE
    applied to q and k (so k is exactly what a K/V cache stores)."""
    b, l, _ = x_btd.shape
    h = rms_norm(x_btd, layer["attn_norm"], eps)
    if "qkv_proj" in layer:  # FUSED_LAYER_PARAMS (decoding): one [D, 3A] GEMM instead of three
        a = n_heads * head_dim
        qkv = _dense(h, layer["qkv_proj"], "qkv_proj")
        q, k, v = (qkv[..., i * a:(i + 1) * a].reshape(b, l, n_heads, head_dim) for i in range(3))
    else:
        q = _dense(h, layer["q_proj"], "query_proj").reshape(b, l, n_heads, head_dim)
        k = _dense(h, layer["k_proj"], "key_proj").reshape(b, l, n_heads, head_dim)
        v = _dense(h, layer["v_proj"], "value_proj").reshape(b, l, n_heads, head_dim)
    # Named after RoPE too: a policy that keeps these does not re-run RoPE in the backward (its backward
    # needs no input), where keeping the projections themselves does.
    return (checkpoint_name(apply_rope(q, cos_blh, sin_blh), "query_rope"),
            checkpoint_name(apply_rope(k, cos_blh, sin_blh), "key_rope"), v)


def attention_output_and_mlp(x_btd: jax.Array, ctx_btnh: jax.Array, layer: dict[str, jax.Array], *,
                             eps: float) -> jax.Array:
    """The rest of one block after attention: residual output projection, then the SwiGLU MLP."""
    b, l, n, hd = ctx_btnh.shape
    ctx_btnh = checkpoint_name(ctx_btnh, "context")
    x_btd = x_btd + _dense(ctx_btnh.reshape(b, l, n * hd), layer["attn_out"], "out_proj")
    x_btd = constrain(x_btd, ("batch", "length", "embed"))

    h = rms_norm(x_btd, layer["ff_norm"], eps)
    if "gate_up_proj" in layer:  # FUSED_LAYER_PARAMS: gate and up in one [D, 2F] GEMM
        gu = _dense(h, layer["gate_up_proj"], "mlpwi")
        f = gu.shape[-1] // 2
        act_btf = jax.nn.silu(gu[..., :f]) * gu[..., f:]
    else:
        act_btf = jax.nn.silu(_dense(h, layer["ff_proj"], "mlpwi_0")) * _dense(h, layer["up_proj"], "mlpwi_1")
    act_btf = constrain(act_btf, ("batch", "length", "mlp"))
    x_btd = x_btd + _dense(act_btf, layer["ff_out"], "mlpwo")
    return constrain(x_btd, ("batch", "length", "embed"))


def layer_forward(x_btd: jax.Array, layer: dict[str, jax.Array], cos_blh: jax.Array, sin_blh: jax.Array,
                  valid_bl: jax.Array | None, *, n_heads: int, head_dim: int, eps: float,
                  attention_impl: str) -> jax.Array:
    """One block. x: [B, L, D] in the compute dtype; `layer` maps LAYER_PARAMS to one layer's arrays
    (norm scales [D], kernels [in, out]; any dtype, cast to x's dtype at use)."""
    q, k, v = attention_inputs(x_btd, layer, cos_blh, sin_blh, n_heads=n_heads, head_dim=head_dim, eps=eps)
    ctx = dot_product_attention(q, k, v, valid_bl, attention_impl)
    return attention_output_and_mlp(x_btd, ctx, layer, eps=eps)


def layer_forward_kv(x_btd: jax.Array, layer: dict[str, jax.Array], cos_blh: jax.Array, sin_blh: jax.Array,
                     valid_bl: jax.Array | None, *, n_heads: int, head_dim: int, eps: float,
                     attention_impl: str, context_kv: tuple | None = None, out_rows=None
                     ) -> tuple[jax.Array, jax.Array, jax.Array]:
    """One block that also returns its own K/V (k after RoPE): (x_out [B, T, D], k, v [B, T, N, H]).

    context_kv: None (attend to the T positions themselves, i.e. `layer_forward`), or
      (k_ctx [B, C, N, H], v_ctx [B, C, N, H], valid_ctx bool[B, C] | None): cached keys/values of C
      other positions; the T queries attend to those C keys plus their own T keys (bidirectional).
    out_rows: None, or static row indices int[R] (no context_kv): x_out is [B, R, D], those rows of the
      full result (pad rows too: their attention output is zero, as in the full forward); K/V still
      cover all T rows.
    """
    q, k, v = attention_inputs(x_btd, layer, cos_blh, sin_blh, n_heads=n_heads, head_dim=head_dim, eps=eps)
    if out_rows is not None:
        if context_kv is not None:
            raise ValueError("layer_forward_kv: out_rows needs context_kv=None")
        ctx = attention_over_keys(q[:, out_rows], k, v, valid_bl, attention_impl)
        if valid_bl is not None:
            ctx = jnp.where(valid_bl[:, out_rows, None, None], ctx, jnp.zeros((), ctx.dtype))
        return attention_output_and_mlp(x_btd[:, out_rows], ctx, layer, eps=eps), k, v
    if context_kv is None:
        ctx = dot_product_attention(q, k, v, valid_bl, attention_impl)
    else:
        k_ctx, v_ctx, valid_ctx = context_kv
        ctx = attention_with_context(q, k, v, valid_bl, k_ctx, v_ctx, valid_ctx, attention_impl)
    return attention_output_and_mlp(x_btd, ctx, layer, eps=eps), k, v


def layer_forward_into_cache(x_btd: jax.Array, layer: dict[str, jax.Array], cos_blh: jax.Array, sin_blh: jax.Array,
                             valid_bt: jax.Array | None, k_all: jax.Array, v_all: jax.Array, index,
                             runs: tuple[tuple[int, int, int], ...], key_valid_bs: jax.Array | None, *,
                             n_heads: int, head_dim: int, eps: float, attention_impl: str
                             ) -> tuple[jax.Array, jax.Array, jax.Array]:
    """One block of a cached step whose own K/V go into the cache before it attends (one softmax).

    k_all, v_all: the whole cache [L, B, S, N, H]; index: this layer (int or traced int32).
    runs: static (first token, first cache row, count) triples: token rows t0..t0+count-1 are written
    to cache rows r0.. of layer `index` (rows not named, e.g. padding, are not written).
    key_valid_bs: bool[B, S] of the cache after the write, or None. Returns (x_out, k_all, v_all).
    """
    q, k, v = attention_inputs(x_btd, layer, cos_blh, sin_blh, n_heads=n_heads, head_dim=head_dim, eps=eps)
    kt, vt = k.astype(k_all.dtype), v.astype(v_all.dtype)
    zero = jnp.zeros((), jnp.int32)
    for t0, r0, n in runs:
        start = (jnp.asarray(index, jnp.int32), zero, jnp.int32(r0), zero, zero)
        k_all = jax.lax.dynamic_update_slice(k_all, kt[None, :, t0:t0 + n], start)
        v_all = jax.lax.dynamic_update_slice(v_all, vt[None, :, t0:t0 + n], start)
    ctx = attention_over_layer_cache(q, k_all, v_all, index, key_valid_bs, attention_impl)
    if valid_bt is not None:
        ctx = jnp.where(valid_bt[:, :, None, None], ctx, jnp.zeros((), ctx.dtype))
    return attention_output_and_mlp(x_btd, ctx, layer, eps=eps), k_all, v_all
