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

The forwards that return or read a K/V cache (decoding) are in kv_forward.py.
"""

from __future__ import annotations

import functools
import math
from typing import Any

import jax
import jax.numpy as jnp
from flax import nnx

from dynin_jax.model.config import ModelConfig
from dynin_jax.model.layers import FUSED_LAYER_PARAMS, LAYER_PARAMS, layer_forward, rms_norm, rope_cos_sin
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
        tokens, attn_mask, positions = check_inputs(cfg, tokens, attn_mask, positions)
        length = tokens.shape[1]
        tokens, attn_mask, positions = _pad_for_cudnn(cfg, tokens, attn_mask, positions)
        x = jnp.take(self.wte.embedding.get_value(), tokens, axis=0).astype(cfg.compute_dtype)
        x = constrain(x, ("batch", "length", "embed"))
        cos, sin = rope_cos_sin(positions, cfg.head_dim, cfg.rope_theta)
        x = _run_layers(cfg, x, self.blocks.arrays(), cos, sin, attn_mask)
        return rms_norm(x[:, :length], self.ln_f.scale.get_value(), cfg.rms_eps)


# cuDNN flash attention's backward rejects odd Q/KV lengths (jax 0.11.2). A multiple of 8 keeps the GEMM rows
# aligned without padding far past the sequence (a power of two was slower; benchmarks/RESULTS.md, issue 5).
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


def check_inputs(cfg: ModelConfig, tokens, attn_mask, positions):
    """tokens int[B, L], attn_mask bool-like[B, L] or None, positions int[B, L] or None (= arange(L) per row)
    -> (int32 tokens, bool mask or None, positions); a ValueError names the array whose shape or dtype is wrong."""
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
    # rematerialised body: the backward then reuses the cast instead of casting each weight again (less
    # time and a lower peak).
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
