"""What decoding needs from the model (`Backbone`), and the transformer of `dynin_jax.model` as one.

`model_backbone(graphdef)` adapts the transformer for decoding: every forward runs on a token count
rounded up to a multiple of `ROW_MULTIPLE` (the extra rows masked out), cached steps write their K/V into
the context cache and attend over it at once (`model.forward_into_cache`, layers unrolled), and on a GPU
that attention is one Pallas kernel per layer (`cached_step_attention`). With `fused_projections=True`
the params argument is `fused_decode_params(params)` (q/k/v and gate/up as one matrix each). Every one
of these computes the same function as the plain model; the measurements behind them are in
benchmarks/RESULTS.md (decode latency, issue 6).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from dynin_jax import model as model_lib
from dynin_jax.model.attention import is_pallas, pallas_blocks
from dynin_jax.model.cache_attention import fits_triton_dot


@dataclasses.dataclass(frozen=True)
class Backbone:
    """What decoding needs from the model (the real one: `model_backbone`; tests pass fakes).

    forward(params, tokens int32[B, L]) -> hidden [B, L, D]
    head(params, hidden [B, T, D], start, stop) -> logits f32[B, T, stop - start]
    forward_kv(params, tokens) -> (hidden [B, L, D], KVCache over L' >= L rows: the L tokens', then any
        padding rows, which its `valid` marks False)                           (cache='prefix' only)
    forward_into_cache(params, tokens [B, A], positions int32[A], cache) -> (hidden [B, A, D], cache')
        (cache='prefix' only): the cache has rows for the A positions (unmarked as keys); each layer
        writes their K/V there and attends over the whole cache; the decoder carries it.
    """

    forward: Callable[..., jax.Array]
    head: Callable[..., jax.Array]
    forward_kv: Callable[..., Any] | None = None
    forward_into_cache: Callable[..., Any] | None = None

    def hidden_at(self, params, tokens, rows) -> jax.Array:
        """forward's hidden at static rows int[R] -> [B, R, D]."""
        return self.forward(params, tokens)[:, rows]

    def hidden_at_and_kv(self, params, tokens, rows):
        """forward_kv with hidden at static rows int[R] only -> (hidden [B, R, D], KVCache)."""
        hidden, kv = self.forward_kv(params, tokens)
        return hidden[:, rows], kv


# XLA pads bf16 GEMM operands to multiples of 8 rows for cuBLAS, once per GEMM and step, unless the
# forward's token count already is one (35 target rows -> 40, a 2083-token query -> 2088).
ROW_MULTIPLE = 8

# The cached steps' attention on a GPU: one Pallas kernel per layer, 64-row key blocks, 8 key splits per
# head (the fastest tiling measured; `model.cache_attention`).
GPU_CACHE_KERNEL = "pallas:64x8"


def cached_step_attention(impl: str, head_dim: int, backend: str | None = None) -> str:
    """Resolve model_backbone's context_attention_impl. "auto": the Pallas cache kernel on a GPU (head_dim
    a power of two >= 16), else XLA's softmax (off the GPU the kernel would only be interpreted; XLA's
    softmax also beat cuDNN for a few query rows over a long cache). "xla" and "pallas[:blocks]" pass
    through."""
    if impl != "auto":
        return impl
    backend = backend or jax.default_backend()
    return GPU_CACHE_KERNEL if backend == "gpu" and fits_triton_dot(head_dim) else "xla"


def check_context_attention(impl: str) -> str:
    """model_backbone's context_attention_impl, checked (a bad Pallas tiling is named now, not at the
    first compile): ValueError unless auto, xla, pallas or pallas:<blocks>."""
    if impl in ("auto", "xla"):
        return impl
    if not isinstance(impl, str) or not is_pallas(impl):
        raise ValueError(f"context_attention_impl={impl!r}: expected auto, xla, pallas or pallas:<blocks>")
    pallas_blocks(impl)
    return impl


def _padded(tokens):
    """tokens [B, T] -> (tokens [B, T + pad], valid bool[B, T + pad] or None, pad), T + pad a multiple of
    ROW_MULTIPLE; the pad rows are neither keys nor kept queries."""
    pad = (-tokens.shape[1]) % ROW_MULTIPLE
    if not pad:
        return tokens, None, 0
    valid = jnp.broadcast_to(jnp.arange(tokens.shape[1] + pad) < tokens.shape[1],
                             (tokens.shape[0], tokens.shape[1] + pad))
    return jnp.pad(tokens, ((0, 0), (0, pad))), valid, pad


def model_backbone(graphdef, *, context_attention_impl: str = "auto", fused_projections: bool = False) -> Backbone:
    """The transformer of `dynin_jax.model` as a Backbone (see the module doc; same results as the model).

    context_attention_impl: attention of the cached steps: "auto" (`cached_step_attention`), "xla", or
    "pallas[:blocks]" (the Pallas cache kernel, interpreted off the GPU). fused_projections: the decoder's
    params argument is `fused_decode_params(params)` (layer weights in 4 GEMMs per layer instead of 7).
    """
    check_context_attention(context_attention_impl)
    if fused_projections:
        def layers(p):
            return {"layers": p["layers"]}

        def state(p):
            return p["state"]
    else:
        def layers(p):
            return {}

        def state(p):
            return p

    def forward(p, t):
        n = t.shape[1]
        tp, valid, _ = _padded(t)
        if fused_projections:  # the fused layout has no K/V-free forward; unused K/V are dropped by XLA
            return model_lib.forward_with_kv(graphdef, state(p), tp, valid, **layers(p))[0][:, :n]
        return model_lib.final_hidden(graphdef, p, tp, valid)[:, :n]

    def forward_kv(p, t):
        n = t.shape[1]
        tp, valid, _ = _padded(t)
        hidden, kv = model_lib.forward_with_kv(graphdef, state(p), tp, valid, **layers(p))
        return hidden[:, :n], kv  # K/V keep the padded rows (valid False there): slicing would copy them

    def forward_into_cache(p, t, pos, c):
        n = t.shape[1]
        tp, valid, pad = _padded(t)
        pos = np.asarray(pos)
        pos_p = np.concatenate([pos, np.full(pad, pos[-1])]) if pad else pos
        head_dim = nnx.merge(graphdef, state(p)).cfg.head_dim  # at trace time
        # cached steps loop over layers in Python (faster than lax.scan for a few rows; the full forward
        # keeps the config's choice)
        hidden, c = model_lib.forward_into_cache(
            graphdef, state(p), tp, c, valid, positions=jnp.asarray(pos_p), rows=pos,
            attention_impl=cached_step_attention(context_attention_impl, head_dim), scan_layers=False, **layers(p))
        return hidden[:, :n], c

    return Backbone(
        forward=forward,
        head=lambda p, h, lo, hi: model_lib.project_logits(state(p), h, lo, hi),
        forward_kv=forward_kv,
        forward_into_cache=forward_into_cache)


def is_fused_params(params) -> bool:
    """Whether `params` is a `fused_decode_params` result (the params of a fused-projection backbone)."""
    return isinstance(params, dict) and set(params) == {"state", "layers"}


def fused_decode_params(params) -> dict:
    """The params argument of decoders built on `model_backbone(..., fused_projections=True)`:
    {"state": params without per-layer arrays, "layers": `model_lib.fuse_projections(params)`}.
    Builds a new copy of the layer weights; drop `params` afterwards to keep one copy on the device."""
    return {"state": model_lib.without_layer_arrays(params), "layers": model_lib.fuse_projections(params)}
