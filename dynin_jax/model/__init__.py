"""The masked-diffusion transformer backbone (SPEC §1): config presets, pure forward, sharding hooks."""

from dynin_jax.model.config import PRESETS, ModelConfig
from dynin_jax.model.kv_cache import KVCache, take_positions
from dynin_jax.model.kv_forward import forward_into_cache, forward_with_context, forward_with_kv
from dynin_jax.model.partitioning import activation_sharding, constrain, logical_to_spec
from dynin_jax.model.remat import REMAT_POLICIES
from dynin_jax.model.transformer import (
    PARAM_PATHS,
    Transformer,
    abstract_params,
    apply,
    count_params,
    final_hidden,
    fuse_projections,
    head_kernel_slice,
    init,
    init_params,
    param_logical_axes,
    param_path,
    project_logits,
    project_with_head,
    without_layer_arrays,
)

__all__ = [
    "KVCache", "PARAM_PATHS", "PRESETS", "REMAT_POLICIES", "ModelConfig", "Transformer", "abstract_params",
    "activation_sharding", "apply", "constrain", "count_params", "final_hidden", "forward_into_cache",
    "forward_with_context", "forward_with_kv", "fuse_projections", "head_kernel_slice", "init", "init_params",
    "logical_to_spec", "param_logical_axes", "param_path", "project_logits", "project_with_head",
    "take_positions", "without_layer_arrays",
]
