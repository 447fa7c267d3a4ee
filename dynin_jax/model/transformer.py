"""The masked-diffusion transformer (SPEC §1): LLaDA-8B topology as an NNX module and pure functions.

Parameters are always stacked over layers (leading axis L), whether the forward scans or loops, and
their paths mirror the LLaDA state dict (conversion is a transpose of each Linear):

    wte/embedding [V, D]             blocks/attn_norm/scale [L, D]   blocks/ff_norm/scale [L, D]
    blocks/{q,k,v}_proj/kernel [L, D, N*H]   blocks/attn_out/kernel [L, N*H, D]
    blocks/{ff,up}_proj/kernel [L, D, F]     blocks/ff_out/kernel [L, F, D]
    ln_f/scale [D]                   head/kernel [D, V]

Typical use:
    graphdef, params = init(cfg, jax.random.key(0))
    logits = jax.jit(apply, static_argnums=0)(graphdef, params, tokens, attn_mask)
"""

from __future__ import annotations

import functools
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from dynin_jax.model.attention import is_pallas
from dynin_jax.model.config import ModelConfig
from dynin_jax.model.kv_cache import KVCache
from dynin_jax.model.layers import (FUSED_LAYER_PARAMS, LAYER_PARAMS, layer_forward, layer_forward_into_cache,
                                   layer_forward_kv, rms_norm, rope_cos_sin)
from dynin_jax.model.partitioning import constrain
from dynin_jax.model.remat import REMAT_POLICIES


class Embedding(nnx.Module):
    def __init__(self, shape: tuple[int, ...], std: float, dtype, key: jax.Array):
        self.embedding = nnx.Param(std * jax.random.normal(key, shape, dtype))


class Dense(nnx.Module):
    def __init__(self, shape: tuple[int, ...], std: float, dtype, key: jax.Array):
        self.kernel = nnx.Param(std * jax.random.normal(key, shape, dtype))


class Norm(nnx.Module):
    def __init__(self, shape: tuple[int, ...], dtype):
        self.scale = nnx.Param(jnp.ones(shape, dtype))


class Blocks(nnx.Module):
    """All L layers' parameters, each stacked on a leading layer axis."""

    def __init__(self, cfg: ModelConfig, key: jax.Array):
        L, D, A, F = cfg.n_layers, cfg.d_model, cfg.qkv_width, cfg.mlp_hidden
        pd, std = cfg.weight_dtype, cfg.init_std
        k = dict(zip(("q_proj", "k_proj", "v_proj", "attn_out", "ff_proj", "up_proj", "ff_out"),
                     jax.random.split(key, 7)))
        self.attn_norm = Norm((L, D), pd)
        self.q_proj = Dense((L, D, A), std, pd, k["q_proj"])
        self.k_proj = Dense((L, D, A), std, pd, k["k_proj"])
        self.v_proj = Dense((L, D, A), std, pd, k["v_proj"])
        self.attn_out = Dense((L, A, D), std, pd, k["attn_out"])
        self.ff_norm = Norm((L, D), pd)
        self.ff_proj = Dense((L, D, F), std, pd, k["ff_proj"])
        self.up_proj = Dense((L, D, F), std, pd, k["up_proj"])
        self.ff_out = Dense((L, F, D), std, pd, k["ff_out"])

    def arrays(self) -> dict[str, jax.Array]:
        """{name: stacked array} for LAYER_PARAMS (norm scales [L, D], kernels [L, in, out])."""
        out = {}
        for name in LAYER_PARAMS:
            mod = getattr(self, name)
            out[name] = (mod.scale if isinstance(mod, Norm) else mod.kernel).get_value()
        return out


class Transformer(nnx.Module):
    def __init__(self, cfg: ModelConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        k_wte, k_blocks, k_head = jax.random.split(rngs.params(), 3)
        pd, std = cfg.weight_dtype, cfg.init_std
        self.wte = Embedding((cfg.vocab_size, cfg.d_model), std, pd, k_wte)
        self.blocks = Blocks(cfg, k_blocks)
        self.ln_f = Norm((cfg.d_model,), pd)
        self.head = Dense((cfg.d_model, cfg.vocab_size), std, pd, k_head)

    def __call__(self, tokens: jax.Array, attn_mask: jax.Array | None = None, *,
                 positions: jax.Array | None = None, return_logits: bool = True,
                 return_hidden: bool = False):
        """tokens: int32[B, L]; attn_mask: bool[B, L] (True = real token) or None (all real);
        positions: int32[B, L] RoPE positions (default arange(L) per row).

        Returns logits fp32[B, L, V], or hidden[B, L, D] (compute dtype; the output of ln_f, i.e. the
        input of the head), or (logits, hidden) when both are asked for.
        """
        if not (return_logits or return_hidden):
            raise ValueError("Transformer: return_logits and return_hidden are both False; nothing to return")
        hidden = self.final_hidden(tokens, attn_mask, positions=positions)
        if not return_logits:
            return hidden
        logits = _project(hidden, self.head.kernel.get_value())
        return (logits, hidden) if return_hidden else logits

    def final_hidden(self, tokens: jax.Array, attn_mask: jax.Array | None = None, *,
                     positions: jax.Array | None = None) -> jax.Array:
        """hidden[B, L, D] after ln_f (compute dtype)."""
        cfg = self.cfg
        tokens, attn_mask, positions = _check_inputs(cfg, tokens, attn_mask, positions)
        length = tokens.shape[1]
        tokens, attn_mask, positions = _pad_for_cudnn(cfg, tokens, attn_mask, positions)
        x = jnp.take(self.wte.embedding.get_value(), tokens, axis=0).astype(cfg.compute_dtype)
        x = constrain(x, ("batch", "length", "embed"))
        cos, sin = rope_cos_sin(positions, cfg.head_dim, cfg.rope_theta)
        x = _run_layers(cfg, x, self.blocks.arrays(), cos, sin, attn_mask)
        return rms_norm(x[:, :length], self.ln_f.scale.get_value(), cfg.rms_eps)


# cuDNN flash attention's backward rejects odd Q/KV lengths (H100, jax 0.11.2). A multiple of 8 keeps the GEMM rows
# aligned: a 1b GP step padded 2011 -> 2016 took 403.6 ms against 408.2 ms padded to 2048, on one H100 in one call
# (benchmarks/RESULTS.md, sixteenth session).
CUDNN_SEQ_MULTIPLE = 8


def _pad_for_cudnn(cfg: ModelConfig, tokens, attn_mask, positions):
    """Right-pad to a multiple of CUDNN_SEQ_MULTIPLE for cuDNN (pads are excluded as keys, so
    valid rows are unchanged); other kernels get the inputs back as they are."""
    length = tokens.shape[1]
    pad = -length % CUDNN_SEQ_MULTIPLE if cfg.attention_impl == "cudnn" else 0
    if not pad:
        return tokens, attn_mask, positions
    if attn_mask is None:
        attn_mask = jnp.ones(tokens.shape, bool)
    widths = ((0, 0), (0, pad))
    return (jnp.pad(tokens, widths), jnp.pad(attn_mask, widths, constant_values=False),
            jnp.pad(positions, widths, mode="edge"))


def _check_inputs(cfg: ModelConfig, tokens, attn_mask, positions):
    tokens = jnp.asarray(tokens)
    if tokens.ndim != 2:
        raise ValueError(f"tokens must be int[B, L], got shape {tokens.shape}")
    if not jnp.issubdtype(tokens.dtype, jnp.integer):
        raise ValueError(f"tokens must be an integer array, got dtype {tokens.dtype}")
    b, l = tokens.shape
    if l > cfg.max_seq_len:
        raise ValueError(f"tokens length {l} exceeds ModelConfig.max_seq_len={cfg.max_seq_len}")
    if attn_mask is not None:
        attn_mask = jnp.asarray(attn_mask)
        if attn_mask.shape != (b, l):
            raise ValueError(f"attn_mask shape {attn_mask.shape} must equal tokens shape {(b, l)}")
        attn_mask = attn_mask.astype(bool)
    if positions is None:
        positions = jnp.broadcast_to(jnp.arange(l, dtype=jnp.int32), (b, l))
    else:
        positions = jnp.asarray(positions)
        if positions.shape != (b, l):
            raise ValueError(f"positions shape {positions.shape} must equal tokens shape {(b, l)}")
    return tokens.astype(jnp.int32), attn_mask, positions


def _run_layers(cfg: ModelConfig, x, layers: dict[str, jax.Array], cos, sin, valid):
    """Scan or loop the block over the stacked per-layer arrays (optionally rematerialised)."""
    layer_fn = functools.partial(layer_forward, n_heads=cfg.n_heads, head_dim=cfg.head_dim,
                                 eps=cfg.rms_eps, attention_impl=cfg.attention_impl)
    body = lambda x_, layer: layer_fn(x_, layer, cos, sin, valid)  # noqa: E731
    # Every use casts a layer weight to the compute dtype, so cast the stacks once, here, outside the
    # rematerialised body: the backward then reuses the cast instead of casting each weight again (the
    # 1b train step: 2 ms less and 1.7 GB lower peak on an H100).
    layers = jax.tree.map(lambda a: a.astype(cfg.compute_dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a,
                          layers)
    policy = REMAT_POLICIES[cfg.remat_policy]
    if cfg.remat_policy != "none":
        # prevent_cse is unneeded inside scan (the loop already blocks CSE) and costs speed there.
        body = jax.checkpoint(body, policy=policy, prevent_cse=not cfg.scan_layers)
    if cfg.scan_layers:
        x, _ = jax.lax.scan(lambda c, layer: (body(c, layer), None), x, layers)
        return x
    for i in range(cfg.n_layers):
        x = body(x, jax.tree.map(lambda a: a[i], layers))
    return x


def _project(hidden_btd: jax.Array, kernel_dv: jax.Array) -> jax.Array:
    """hidden @ kernel with fp32 accumulation and output; the kernel is cast to the hidden's dtype."""
    return jnp.einsum("btd,dv->btv", hidden_btd, kernel_dv.astype(hidden_btd.dtype),
                      preferred_element_type=jnp.float32)


# ---- pure-function API --------------------------------------------------------------------------

def init(cfg: ModelConfig, key: jax.Array) -> tuple[nnx.GraphDef, nnx.State]:
    """Builds the parameters from `key` (deterministic). Returns (graphdef, params state)."""
    return nnx.split(Transformer(cfg, rngs=nnx.Rngs(params=key)), nnx.Param)


def init_params(cfg: ModelConfig, key: jax.Array) -> nnx.State:
    """Only the params state: jittable, e.g. `jax.jit(init_params, static_argnums=0, out_shardings=...)`."""
    return init(cfg, key)[1]


def abstract_params(cfg: ModelConfig) -> tuple[nnx.GraphDef, nnx.State]:
    """(graphdef, params state of jax.ShapeDtypeStruct) without allocating (nnx.eval_shape)."""
    model = nnx.eval_shape(lambda: Transformer(cfg, rngs=nnx.Rngs(params=0)))
    return nnx.split(model, nnx.Param)


def apply(graphdef: nnx.GraphDef, params: nnx.State, tokens: jax.Array, attn_mask: jax.Array | None = None,
          *, positions: jax.Array | None = None, return_logits: bool = True, return_hidden: bool = False):
    """Pure forward (see `Transformer.__call__`); safe under jax.jit / jax.grad w.r.t. `params`."""
    return nnx.merge(graphdef, params)(tokens, attn_mask, positions=positions, return_logits=return_logits,
                                       return_hidden=return_hidden)


def final_hidden(graphdef: nnx.GraphDef, params: nnx.State, tokens: jax.Array,
                 attn_mask: jax.Array | None = None, *, positions: jax.Array | None = None) -> jax.Array:
    """hidden[B, L, D] after ln_f (the input of the head), in the compute dtype."""
    return apply(graphdef, params, tokens, attn_mask, positions=positions, return_logits=False,
                 return_hidden=True)


def _run_layers_kv(cfg: ModelConfig, x, layers: dict[str, jax.Array], cos, sin, valid,
                   context: KVCache | None, attention_impl: str, scan_layers: bool | None = None,
                   out_rows: np.ndarray | None = None):
    """Like `_run_layers` (no remat: inference) but each layer also yields its K/V -> (x, k, v [L, ...]).

    out_rows: None, or static row indices: x comes back for those rows only ([B, R, D]). The last
    layer then computes K/V for every row but its attention output and MLP for those rows alone
    (nothing after it needs the others; 8b prefill: ~1/32 of the FLOPs)."""
    layer_fn = functools.partial(layer_forward_kv, n_heads=cfg.n_heads, head_dim=cfg.head_dim,
                                 eps=cfg.rms_eps, attention_impl=attention_impl)
    ctx_valid = None if context is None else context.valid

    def body(x_, xs, rows=None):
        layer, k_ctx, v_ctx = xs
        ctx = None if k_ctx is None else (k_ctx, v_ctx, ctx_valid)
        x_, k, v = layer_fn(x_, layer, cos, sin, valid, context_kv=ctx, out_rows=rows)
        return x_, (k, v)  # the cache layout [B, T, N, H], as the projections make them

    ctx_k = None if context is None else context.k
    ctx_v = None if context is None else context.v
    n = cfg.n_layers
    at = lambda a, i: None if a is None else a[i]  # noqa: E731
    last = lambda i: (jax.tree.map(lambda a: a[i], layers), at(ctx_k, i), at(ctx_v, i))  # noqa: E731
    if cfg.scan_layers if scan_layers is None else scan_layers:
        if out_rows is None:
            x, (k, v) = jax.lax.scan(body, x, (layers, ctx_k, ctx_v))
            return x, k, v
        # Loop over the first L-1 layers by index into the whole stacks (slicing the stacks [:-1] would
        # copy them), writing K/V into full [L, ...] buffers in place; then the row-restricted last layer.
        # fori_loop: the index is the loop counter itself (an index read from an arange made the 8b
        # prefill 61.5 ms on an H100; this loop 54.7 ms, still slower than the plain scan's 52.8 ms).
        def step(i, carry):
            x_, kb, vb = carry
            take = lambda a: None if a is None else jax.lax.dynamic_index_in_dim(a, i, keepdims=False)  # noqa: E731
            x_, (k, v) = body(x_, (jax.tree.map(take, layers), take(ctx_k), take(ctx_v)))
            return (x_, jax.lax.dynamic_update_index_in_dim(kb, k, i, 0),
                    jax.lax.dynamic_update_index_in_dim(vb, v, i, 0))
        b, t = x.shape[:2]
        buf = jnp.zeros((n, b, t, cfg.n_heads, cfg.head_dim), x.dtype)
        x, kb, vb = jax.lax.fori_loop(0, n - 1, step, (x, buf, buf))
        x, (k, v) = body(x, last(n - 1), out_rows)
        return x, kb.at[n - 1].set(k), vb.at[n - 1].set(v)
    ks, vs = [], []
    for i in range(n):
        x, (k, v) = body(x, last(i), out_rows if i == n - 1 else None)
        ks.append(k)
        vs.append(v)
    return x, jnp.stack(ks), jnp.stack(vs)


def _check_cache(cfg: ModelConfig, cache: KVCache, batch: int, rows: str) -> None:
    """A clear error unless cache k/v are [L, B, rows, N, H] for this model and batch."""
    if (cache.k.ndim != 5 or cache.k.shape[:2] != (cfg.n_layers, batch)
            or cache.k.shape[3:] != (cfg.n_heads, cfg.head_dim) or cache.v.shape != cache.k.shape):
        raise ValueError(f"KV cache k {cache.k.shape} / v {cache.v.shape} must be [L={cfg.n_layers}, "
                         f"B={batch}, {rows}, N={cfg.n_heads}, H={cfg.head_dim}]")


def _inference_inputs(graphdef, params, tokens, attn_mask, positions, attention_impl, layers, cache_kernels=False):
    """The shared start of the inference forwards: checked inputs (positions int[T] broadcast over the
    batch), embeddings, RoPE tables, the attention kernel and the stacked layer arrays
    -> (model, tokens, attn_mask, x [B, T, D], cos, sin, impl, layers)."""
    model = nnx.merge(graphdef, params)
    cfg = model.cfg
    tokens = jnp.asarray(tokens)
    if positions is not None:
        positions = jnp.asarray(positions)
        if positions.ndim == 1 and tokens.ndim == 2:
            positions = jnp.broadcast_to(positions, tokens.shape)
    tokens, attn_mask, positions = _check_inputs(cfg, tokens, attn_mask, positions)
    x = jnp.take(model.wte.embedding.get_value(), tokens, axis=0).astype(cfg.compute_dtype)
    x = constrain(x, ("batch", "length", "embed"))
    cos, sin = rope_cos_sin(positions, cfg.head_dim, cfg.rope_theta)
    impl = attention_impl or cfg.attention_impl
    if impl not in ("xla", "cudnn") and not (cache_kernels and is_pallas(impl)):
        raise ValueError(f"attention_impl={impl!r} must be 'xla' or 'cudnn'"
                         + (" or 'pallas[:blocks]'" if cache_kernels else ""))
    blocks = model.blocks.arrays() if layers is None else layers
    return model, tokens, attn_mask, x, cos, sin, impl, blocks


def _forward_kv(graphdef, params, tokens, attn_mask, positions, context: KVCache | None,
                attention_impl: str | None = None, layers: dict[str, jax.Array] | None = None,
                scan_layers: bool | None = None, out_rows=None):
    model, tokens, attn_mask, x, cos, sin, impl, blocks = _inference_inputs(
        graphdef, params, tokens, attn_mask, positions, attention_impl, layers)
    cfg = model.cfg
    if context is not None:
        _check_cache(cfg, context, tokens.shape[0], "C")
    if out_rows is not None:
        out_rows = np.asarray(out_rows)
        if out_rows.ndim != 1 or out_rows.size == 0 or out_rows.min() < 0 or out_rows.max() >= tokens.shape[1]:
            raise ValueError(f"out_rows must be a non-empty 1-D array of row indices in [0, {tokens.shape[1]}), "
                             f"got {out_rows.tolist() if out_rows.size <= 8 else out_rows.shape}")
    x, k, v = _run_layers_kv(cfg, x, blocks, cos, sin, attn_mask, context, impl, scan_layers, out_rows)
    hidden = rms_norm(x, model.ln_f.scale.get_value(), cfg.rms_eps)
    return hidden, KVCache(k, v, attn_mask)


def forward_with_kv(graphdef: nnx.GraphDef, params: nnx.State, tokens: jax.Array,
                    attn_mask: jax.Array | None = None, *, positions: jax.Array | None = None,
                    layers: dict[str, jax.Array] | None = None,
                    out_rows=None) -> tuple[jax.Array, KVCache]:
    """Full forward that also returns every layer's K/V.

    tokens: int32[B, S]; attn_mask: bool[B, S] or None. Returns (hidden [B, S, D] after ln_f, equal to
    `final_hidden`; KVCache with k, v [L, B, S, N, H] (k after RoPE) and valid = attn_mask).
    layers: stacked layer arrays to use instead of params' blocks (e.g. `fuse_projections(params)`).
    out_rows: None, or static row indices int[R]: hidden is [B, R, D], equal to `final_hidden[:, out_rows]`,
    computed without the last layer's attention output and MLP on the other rows (K/V unchanged).
    """
    return _forward_kv(graphdef, params, tokens, attn_mask, positions, None, layers=layers, out_rows=out_rows)


def forward_with_context(graphdef: nnx.GraphDef, params: nnx.State, tokens: jax.Array, context: KVCache,
                         attn_mask: jax.Array | None = None, *, positions: jax.Array,
                         attention_impl: str | None = None, layers: dict[str, jax.Array] | None = None,
                         scan_layers: bool | None = None) -> tuple[jax.Array, KVCache]:
    """Forward of T positions that attend to cached K/V of C other positions plus their own.

    tokens: int32[B, T]; positions: int[B, T] or int[T] (their RoPE positions in the full sequence,
    required); context: KVCache [L, B, C, N, H]; attn_mask: bool[B, T] or None.
    attention_impl: overrides ModelConfig.attention_impl for this call ("xla" attends without
    concatenating the cached keys; on GPU it beat cuDNN for 35 queries x 2k keys, jax_stack.md §12).
    Returns (hidden [B, T, D] after ln_f; KVCache of the T positions). With `context` taken from
    `forward_with_kv` of the same full sequence, hidden equals that forward's rows at `positions`.
    layers: as in `forward_with_kv`. scan_layers: overrides ModelConfig.scan_layers for this call
    (a Python loop over layers: the cached decode step ran 3 % faster that way on an H100).
    """
    return _forward_kv(graphdef, params, tokens, attn_mask, positions, context, attention_impl, layers=layers,
                       scan_layers=scan_layers)


def row_runs(rows) -> tuple[tuple[int, int, int], ...]:
    """Static rows int[R] -> maximal (first index into rows, first row, count) runs of consecutive rows."""
    rows = np.asarray(rows, np.int64)
    runs, start = [], 0
    for i in range(1, rows.size + 1):
        if i == rows.size or rows[i] != rows[i - 1] + 1:
            runs.append((start, int(rows[start]), i - start))
            start = i
    return tuple(runs)


def forward_into_cache(graphdef: nnx.GraphDef, params: nnx.State, tokens: jax.Array, cache: KVCache,
                       attn_mask: jax.Array | None = None, *, positions: jax.Array, rows,
                       attention_impl: str | None = None, layers: dict[str, jax.Array] | None = None,
                       scan_layers: bool | None = None) -> tuple[jax.Array, KVCache]:
    """`forward_with_context` for a cache that already has rows for the recomputed positions.

    tokens: int32[B, T]; positions: int[T] (RoPE positions); rows: static int[R], R <= T: the cache rows
    of the first R tokens (the others, e.g. padding, are computed but not written). Every layer writes
    its K/V of those tokens into `cache` (whose other rows are the context; stale values there are
    overwritten first), then attends over the whole cache with one softmax; keys are `cache.valid`
    plus `rows`. attention_impl: as in `forward_with_context`, or "pallas[:blocks]" (one Pallas kernel
    per layer, `model.cache_attention`). Returns (hidden [B, T, D] after ln_f, the updated KVCache); hidden equals
    `forward_with_context`'s over the same context. Carried through a loop, the cache is updated in
    place, and the cached step reads each layer's keys once, in one GEMM (or cuDNN kernel) instead of two.
    """
    model, tokens, attn_mask, x, cos, sin, impl, blocks = _inference_inputs(
        graphdef, params, tokens, attn_mask, positions, attention_impl, layers, cache_kernels=True)
    cfg = model.cfg
    b, t = tokens.shape
    _check_cache(cfg, cache, b, "S")
    rows = np.asarray(rows)
    if rows.ndim != 1 or not 0 < rows.size <= t or rows.min() < 0 or rows.max() >= cache.length:
        raise ValueError(f"rows must be 1-D with 1..{t} cache rows in [0, {cache.length}), got shape {rows.shape}")
    key_valid = None if cache.valid is None else cache.valid.at[:, rows].set(True)
    layer_fn = functools.partial(layer_forward_into_cache, runs=row_runs(rows), key_valid_bs=key_valid,
                                 n_heads=cfg.n_heads, head_dim=cfg.head_dim, eps=cfg.rms_eps, attention_impl=impl)
    k_all, v_all = cache.k, cache.v
    if cfg.scan_layers if scan_layers is None else scan_layers:
        def step(i, carry):  # the index is the loop counter (see _run_layers_kv)
            x_, ka, va = carry
            layer = jax.tree.map(lambda a: jax.lax.dynamic_index_in_dim(a, i, keepdims=False), blocks)
            return layer_fn(x_, layer, cos, sin, attn_mask, ka, va, i)
        x, k_all, v_all = jax.lax.fori_loop(0, cfg.n_layers, step, (x, k_all, v_all))
    else:
        for i in range(cfg.n_layers):
            x, k_all, v_all = layer_fn(x, jax.tree.map(lambda a: a[i], blocks), cos, sin, attn_mask, k_all, v_all, i)
    return rms_norm(x, model.ln_f.scale.get_value(), cfg.rms_eps), KVCache(k_all, v_all, cache.valid)


_FUSED_FROM = {"qkv_proj": ("q_proj", "k_proj", "v_proj"), "gate_up_proj": ("ff_proj", "up_proj")}


def fuse_projections(params: Any) -> dict[str, jax.Array]:
    """The layer weights of `params` in the decoding layout FUSED_LAYER_PARAMS (a new copy).

    Returns {name: stacked array}: qkv_proj [L, D, 3A] = [q | k | v], gate_up_proj [L, D, 2F] =
    [ff_proj | up_proj], and attn_norm, attn_out, ff_norm, ff_out as they are. Pass it as `layers=` to
    `forward_with_kv` / `forward_with_context`: the same function of the same weights, in 4 GEMMs per
    layer instead of 7 (for decoding, where a step multiplies few rows by every weight).
    """
    out = {}
    for name in FUSED_LAYER_PARAMS:
        parts = _FUSED_FROM.get(name, (name,))
        arrays = [_get(params, "blocks", p, "scale" if p.endswith("norm") else "kernel") for p in parts]
        out[name] = arrays[0] if len(arrays) == 1 else jnp.concatenate(arrays, axis=-1)
    return out


def without_layer_arrays(params: Any) -> Any:
    """`params` with every blocks/* array replaced by a zero-size [L, 0] placeholder (same tree).

    For decoding with `fuse_projections` layers, which hold the same weights: the embedding, ln_f and
    head stay, and the per-layer weights are not kept twice on the device.
    """
    def drop(path, x):
        names = param_path(path).split("/")
        return jnp.zeros(x.shape[:1] + (0,), x.dtype) if names[0] == "blocks" else x
    return jax.tree_util.tree_map_with_path(drop, params)


def _get(params: Any, *path: str) -> jax.Array:
    node = params
    for p in path:
        node = node[p]
    return node.get_value() if isinstance(node, nnx.Variable) else node


def head_kernel_slice(params: Any, vocab_start: int, vocab_stop: int) -> jax.Array:
    """head/kernel[:, start:stop]: [D, stop-start] in the params' dtype. `params` as in `project_logits`."""
    kernel = _get(params, "head", "kernel")
    if not 0 <= vocab_start < vocab_stop <= kernel.shape[-1]:
        raise ValueError(f"head/kernel slice [{vocab_start}, {vocab_stop}): need 0 <= vocab_start < vocab_stop <= "
                         f"{kernel.shape[-1]} (the vocabulary size)")
    return kernel[:, vocab_start:vocab_stop]


def project_with_head(hidden_btd: jax.Array, kernel_slice: jax.Array) -> jax.Array:
    """hidden (already ln_f-normalised) @ a slice of head/kernel -> fp32[B, T, slice width], cast as
    `project_logits` casts (training differentiates w.r.t. the slice alone; see train/step.py)."""
    return _project(hidden_btd, kernel_slice)


def project_logits(params: Any, hidden_btd: jax.Array, vocab_start: int, vocab_stop: int) -> jax.Array:
    """hidden (already ln_f-normalised) @ head/kernel[:, start:stop] -> fp32[B, T, stop-start].

    Equals `logits[..., start:stop]` of the full forward (same casting), without [B, T, V].
    `params` is the params state (or its `nnx.to_pure_dict`).
    """
    return _project(hidden_btd, head_kernel_slice(params, vocab_start, vocab_stop))


_LOGICAL_AXES: dict[str, tuple[str, ...]] = {
    "wte/embedding": ("vocab", "embed"),
    "blocks/attn_norm/scale": ("layers", "embed"),
    "blocks/q_proj/kernel": ("layers", "embed", "heads"),
    "blocks/k_proj/kernel": ("layers", "embed", "heads"),
    "blocks/v_proj/kernel": ("layers", "embed", "heads"),
    "blocks/attn_out/kernel": ("layers", "heads", "embed"),
    "blocks/ff_norm/scale": ("layers", "embed"),
    "blocks/ff_proj/kernel": ("layers", "embed", "mlp"),
    "blocks/up_proj/kernel": ("layers", "embed", "mlp"),
    "blocks/ff_out/kernel": ("layers", "mlp", "embed"),
    "ln_f/scale": ("embed",),
    "head/kernel": ("embed", "vocab"),
}
PARAM_PATHS: tuple[str, ...] = tuple(_LOGICAL_AXES)


def param_path(path) -> str:
    """A jax key path into a params tree -> its name in PARAM_PATHS, e.g. 'blocks/q_proj/kernel'."""
    names = []
    for entry in path:
        name = getattr(entry, "key", getattr(entry, "name", None))
        if name is None:
            name = getattr(entry, "idx", entry)
        names.append(str(name))
    if names and names[-1] == "value":  # nnx.Variable's own pytree child
        names = names[:-1]
    return "/".join(names)


def param_logical_axes(params: Any) -> Any:
    """Same structure as `params` (a params State, its pure dict, or an abstract State) with each
    array replaced by a tuple of logical axis names. Map to PartitionSpecs with e.g.
    `jax.tree.map(lambda ax: logical_to_spec(ax, rules), axes, is_leaf=lambda x: isinstance(x, tuple))`."""
    def axes(path, leaf):
        key = param_path(path)
        if key not in _LOGICAL_AXES:
            raise ValueError(f"param_logical_axes: unknown parameter path {key!r}; expected one of {PARAM_PATHS}")
        names = _LOGICAL_AXES[key]
        if len(names) != len(leaf.shape):
            raise ValueError(f"param_logical_axes: {key} has shape {tuple(leaf.shape)}, expected rank {len(names)}")
        return names
    return jax.tree_util.tree_map_with_path(axes, params)


def count_params(params: Any) -> int:
    """Number of scalars in a params tree (arrays or ShapeDtypeStructs)."""
    return sum(math.prod(x.shape) for x in jax.tree.leaves(params))
