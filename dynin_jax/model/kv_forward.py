"""The forwards that return or read a K/V cache (decoding), over the parameters of transformer.py.

    forward_with_kv       the full forward, plus every layer's K/V (a prefill)
    forward_with_context  T positions attending to a cached context of C others plus themselves
    forward_into_cache    the same with the T positions' rows already in the cache, written in place

Given a context cached from the same sequence, each equals the plain forward (`transformer.final_hidden`) on
the rows it returns.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from dynin_jax.model.attention import is_pallas
from dynin_jax.model.config import ModelConfig
from dynin_jax.model.kv_cache import KVCache
from dynin_jax.model.layers import layer_forward_into_cache, layer_forward_kv, rms_norm, rope_cos_sin
from dynin_jax.model.partitioning import constrain
from dynin_jax.model.transformer import check_inputs


def _run_layers_kv(cfg: ModelConfig, x, layers: dict[str, jax.Array], cos, sin, valid,
                   context: KVCache | None, attention_impl: str, scan_layers: bool | None = None,
                   out_rows: np.ndarray | None = None):
    """Like `transformer._run_layers` (no remat: inference) but each layer also yields its K/V -> (x, k, v [L, ...]).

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
        # fori_loop: the index is the loop counter itself (an index read from an arange was slower; the
        # timings are in benchmarks/RESULTS.md, decode latency).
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
    tokens, attn_mask, positions = check_inputs(cfg, tokens, attn_mask, positions)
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
    (a Python loop over layers: the cached decode step ran faster that way).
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
