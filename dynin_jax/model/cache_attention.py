"""Few query rows attending over a whole K/V cache in one Pallas kernel (the cached decode step).

XLA runs `attention.attention_over_cache` as two GEMMs and a handful of small softmax fusions per layer;
at 40 queries x 2,088 keys each of those kernels is a few microseconds of mostly launch and tail, and the
layer repeats them 32 times per step. Here one program per (batch, head) and key split streams its keys
and values once, in `block_k`-row blocks, with an online softmax (fp32 logits, statistics and
accumulator); with `splits > 1` the per-split partial results are merged by a small XLA fusion.

The cache is read as stored, [L, B, S, N, H]: a block is `block_k` rows of one head, H contiguous values
per row at a stride of N x H. Any key mask works (holes too): the mask is read per block. Lowered through
Pallas-Triton on a GPU; elsewhere it runs in Pallas' interpreter (tests, CPU), which is exact but slow.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plgpu

_NEG = -1e30  # finite "minus infinity": masked logits, and the running max before any valid key


class Tiling:
    """Mixin of the Pallas tilings: 'AxBx...' text <-> the dataclass's int fields (trailing ones optional)."""

    @classmethod
    def parse(cls, text: str):
        names = [f.name for f in dataclasses.fields(cls)]
        try:
            vals = [int(v) for v in text.lower().split("x")]
        except ValueError:
            vals = []
        if not 1 <= len(vals) <= len(names) or min(vals) < 1:
            example = "x".join(str(getattr(cls(), n)) for n in names)
            raise ValueError(f"{cls.__name__} {text!r}: expected '{' x '.join(names[:1])} [x {' x '.join(names[1:])}]' "
                             f"of positive integers, e.g. '{example}'")
        return cls(*vals)

    def tag(self) -> str:
        return "x".join(str(getattr(self, f.name)) for f in dataclasses.fields(self))


def triton_rows(m: int) -> int:
    """Rows to pad m to: Triton's dot needs >= 16 rows and power-of-two block sides."""
    return max(16, 1 << (m - 1).bit_length())


def triton_params(num_warps: int, num_stages: int):
    """Pallas-Triton compiler parameters (the class is named differently across jax versions)."""
    cls = getattr(plgpu, "CompilerParams", None) or getattr(plgpu, "TritonCompilerParams", None)
    return None if cls is None else cls(num_warps=num_warps, num_stages=num_stages)


@dataclass(frozen=True)
class CacheAttentionBlocks(Tiling):
    """Tiling of `cache_attention`: key rows per block, key splits per head, Triton warps and stages.
    `CacheAttentionBlocks.parse('64x8x4x2')`; trailing fields optional."""

    block_k: int = 64
    splits: int = 1
    num_warps: int = 4
    num_stages: int = 2


def fits_triton_dot(n: int) -> bool:
    """Whether n can be a side of the kernel's dots (head size, key block): a power of two >= 16."""
    return n >= 16 and not n & (n - 1)


def _kernel(layer_ref, q_ref, k_ref, v_ref, valid_ref, *out_refs, n_heads: int, batch: int, s_len: int,
            split_len: int, block_k: int, scale: float):
    bn, sp = pl.program_id(0), pl.program_id(1)
    b, head = bn // n_heads, bn % n_heads
    lb = layer_ref[0] * batch + b  # this (layer, batch) of the [L * B, S, N * H] cache
    q = q_ref[bn]  # [TP, H]
    tp, h = q.shape
    cols = pl.ds(head * h, h)  # this head's values of a row
    first = sp * split_len
    n_blocks = jnp.clip((s_len - first + block_k - 1) // block_k, 0, split_len // block_k)

    def body(i, carry):
        acc, m, l = carry
        start = first + i * block_k
        inb = start + jnp.arange(block_k) < s_len
        kb = plgpu.load(k_ref.at[lb, pl.ds(start, block_k), cols], mask=inb[:, None], other=0)
        vb = plgpu.load(v_ref.at[lb, pl.ds(start, block_k), cols], mask=inb[:, None], other=0)
        ok = (plgpu.load(valid_ref.at[b, pl.ds(start, block_k)], mask=inb, other=0) != 0) & inb
        x = jnp.dot(q, kb.T, preferred_element_type=jnp.float32) * scale  # [TP, BK]
        x = jnp.where(ok[None, :], x, _NEG)
        m_new = jnp.maximum(m, jnp.max(x, axis=1))
        p = jnp.where(ok[None, :], jnp.exp(x - m_new[:, None]), 0.0)
        corr = jnp.exp(m - m_new)
        l = l * corr + jnp.sum(p, axis=1)
        acc = acc * corr[:, None] + jnp.dot(p.astype(vb.dtype), vb, preferred_element_type=jnp.float32)
        return acc, m_new, l

    init = (jnp.zeros((tp, h), jnp.float32), jnp.full((tp,), _NEG, jnp.float32), jnp.zeros((tp,), jnp.float32))
    acc, m, l = jax.lax.fori_loop(0, n_blocks, body, init)
    if len(out_refs) == 1:  # one split: normalise here
        (o_ref,) = out_refs
        o_ref[bn] = (acc / jnp.where(l > 0, l, 1.0)[:, None]).astype(o_ref.dtype)
    else:
        o_ref, m_ref, l_ref = out_refs
        o_ref[sp, bn] = acc
        m_ref[sp, bn] = m
        l_ref[sp, bn] = l


def cache_attention(q_btnh: jax.Array, k_bsnh: jax.Array, v_bsnh: jax.Array, key_valid_bs: jax.Array | None = None,
                    layer=None, blocks: CacheAttentionBlocks = CacheAttentionBlocks(),
                    interpret: bool | None = None) -> jax.Array:
    """T queries attend to the S cache rows (non-causal, scale 1/sqrt(H)); same contract and result as
    `attention.attention_over_cache(..., impl="xla")`.

    q_btnh: [B, T, N, H]; k_bsnh, v_bsnh: [B, S, N, H] (the KVCache layout, read as stored), or the
    whole cache [L, B, S, N, H] with `layer` (int, or traced int32 in [0, L)) naming the layer to read:
    the kernel indexes it itself, so no layer slice is copied out of the cache.
    key_valid_bs: bool[B, S] or None (all real). A query with no real key gets 0.
    H must be a power of two >= 16; block_k a power of two >= 16. `interpret=None` interprets
    everywhere except on a GPU. Returns [B, T, N, H] in q's dtype.
    """
    b, t, n, h = q_btnh.shape
    shapes = f"keys {k_bsnh.shape} / values {v_bsnh.shape}"
    if k_bsnh.ndim == 4 and layer is None:
        k_bsnh, v_bsnh, layer = k_bsnh[None], v_bsnh[None], 0
    if (k_bsnh.ndim != 5 or layer is None or k_bsnh.shape[1] != b or k_bsnh.shape[3:] != (n, h)
            or v_bsnh.shape != k_bsnh.shape):
        raise ValueError(f"cache_attention: {shapes} must be [B={b}, S, N={n}, H={h}], or [L, B, S, N, H] "
                         f"with a layer index, for queries {q_btnh.shape}")
    n_layers, s = k_bsnh.shape[0], k_bsnh.shape[2]
    if isinstance(layer, (int, np.integer)) and not 0 <= layer < n_layers:  # a traced index is the caller's to bound
        raise ValueError(f"cache_attention: layer={layer} is outside the cache's {n_layers} layers")
    if key_valid_bs is not None and key_valid_bs.shape != (b, s):
        raise ValueError(f"cache_attention: key_valid {key_valid_bs.shape} must be [B={b}, S={s}]")
    bl = blocks
    for name, v in (("H", h), ("block_k", bl.block_k)):
        if not fits_triton_dot(v):
            raise ValueError(f"cache_attention: {name}={v} must be a power of two >= 16")
    if interpret is None:
        interpret = jax.default_backend() != "gpu"
    return _cache_attention(q_btnh, k_bsnh, v_bsnh, key_valid_bs, jnp.reshape(jnp.asarray(layer, jnp.int32), (1,)),
                            blocks=bl, interpret=interpret)


@functools.partial(jax.jit, static_argnames=("blocks", "interpret"))
def _cache_attention(q_btnh, k_lbsnh, v_lbsnh, key_valid_bs, layer, *, blocks: CacheAttentionBlocks,
                     interpret: bool):
    """cache_attention after its checks: k, v [L, B, S, N, H]; layer int32[1]."""
    b, t, n, h = q_btnh.shape
    n_layers, s = k_lbsnh.shape[0], k_lbsnh.shape[2]
    bl = blocks
    tp = triton_rows(t)
    split_len = -(-s // (bl.splits * bl.block_k)) * bl.block_k  # a whole number of blocks per split
    q = jnp.swapaxes(q_btnh, 1, 2).reshape(b * n, t, h).astype(k_lbsnh.dtype)
    q = jnp.pad(q, ((0, 0), (0, tp - t), (0, 0)))
    valid = (jnp.ones((b, s), jnp.int32) if key_valid_bs is None else key_valid_bs.astype(jnp.int32))
    kernel = functools.partial(_kernel, n_heads=n, batch=b, s_len=s, split_len=split_len,
                               block_k=bl.block_k, scale=1.0 / float(np.sqrt(h)))
    if bl.splits == 1:
        out_shape = jax.ShapeDtypeStruct((b * n, tp, h), q_btnh.dtype)
    else:
        out_shape = (jax.ShapeDtypeStruct((bl.splits, b * n, tp, h), jnp.float32),
                     jax.ShapeDtypeStruct((bl.splits, b * n, tp), jnp.float32),
                     jax.ShapeDtypeStruct((bl.splits, b * n, tp), jnp.float32))
    params = None if interpret else triton_params(bl.num_warps, bl.num_stages)
    extra = {} if params is None else {"compiler_params": params}
    out = pl.pallas_call(kernel, out_shape=out_shape, grid=(b * n, bl.splits), interpret=interpret,
                         name="cache_attention", **extra)(
        layer, q, k_lbsnh.reshape(n_layers * b, s, n * h), v_lbsnh.reshape(n_layers * b, s, n * h), valid)
    if bl.splits > 1:
        o, m, l = out
        w = jnp.exp(m - jnp.max(m, axis=0, keepdims=True))
        den = jnp.sum(w * l, axis=0)
        out = (jnp.sum(w[..., None] * o, axis=0) / jnp.where(den > 0, den, 1.0)[..., None]).astype(q_btnh.dtype)
    return jnp.swapaxes(out[:, :t].reshape(b, n, t, h), 1, 2)
