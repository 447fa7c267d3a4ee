"""Named rematerialisation policies (MaxText naming); the config holds only the name.

The forward tags activations with `jax.ad_checkpoint.checkpoint_name`:
`query_proj`, `key_proj`, `value_proj` (q/k/v projections, before RoPE; `qkv_proj` when they are fused),
`query_rope`, `key_rope` (q and k after RoPE), `context` (attention output, [B, T, N, H]), `out_proj`
(attention output projection), `mlpwi_0` (gate, ff_proj), `mlpwi_1` (up_proj; `mlpwi` for both fused),
`mlpwo` (ff_out). A policy decides which of them the backward pass keeps instead of recomputing; the
layer input is always kept.

`minimal_with_attention` keeps q and k after RoPE where `minimal` keeps them before (same bytes; the
backward of RoPE needs no input, so nothing re-runs RoPE), and also what cuDNN's flash attention returns
for its backward (the output and the softmax statistics), so the backward does not run the attention
forward a second time; naming the attention output (`minimal_with_context`) cannot do that, the
statistics are not named.
"""

from __future__ import annotations

import difflib

import jax

_cp = jax.checkpoint_policies

QKV_NAMES = ("query_proj", "key_proj", "value_proj", "qkv_proj")
PROJ_NAMES = QKV_NAMES + ("out_proj",)
MLP_NAMES = ("mlpwi_0", "mlpwi_1", "mlpwi", "mlpwo")
ROPE_NAMES = ("query_rope", "key_rope")
CONTEXT_NAME = "context"
# Primitives of jax's cuDNN flash attention forward (jax._src.cudnn.fused_attention_stablehlo): the
# wrapper is what a traced jaxpr holds; its outputs are the attention output and the softmax statistics.
ATTENTION_KERNEL_PRIMITIVES = ("dot_product_attention_fwd_wrapper", "dot_product_attention_fwd")


def attention_kernel_outputs(prim, *_, **__) -> bool:
    """Checkpoint policy: save the outputs of the cuDNN flash attention forward."""
    return prim.name in ATTENTION_KERNEL_PRIMITIVES


# "none" -> no jax.checkpoint at all (every intermediate saved); every other entry wraps each layer.
REMAT_POLICIES = {
    "none": None,
    "full": _cp.nothing_saveable,
    "save_qkv": _cp.save_only_these_names(*QKV_NAMES),
    "save_dots": _cp.dots_saveable,
    "minimal": _cp.save_only_these_names(*PROJ_NAMES, *MLP_NAMES),
    "minimal_with_context": _cp.save_only_these_names(*PROJ_NAMES, *MLP_NAMES, CONTEXT_NAME),
    "minimal_with_attention": _cp.save_from_both_policies(
        _cp.save_only_these_names(*ROPE_NAMES, "value_proj", "qkv_proj", "out_proj", *MLP_NAMES),
        attention_kernel_outputs),
}


def check_policy_name(name: str, field: str = "remat_policy") -> None:
    """Raises a ValueError naming `field` (with the closest known name) when `name` is unknown."""
    if name not in REMAT_POLICIES:
        close = difflib.get_close_matches(str(name), list(REMAT_POLICIES), n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise ValueError(f"{field}={name!r} is not a known remat policy; expected one of "
                         f"{sorted(REMAT_POLICIES)}{hint}")
