"""LLaDA state-dict names <-> our parameter paths (upstream_architecture.md §1.2).

Every upstream Linear is stored [out, in]; our kernels are [in, out] (stacked over layers), so a
kernel converts by a transpose. The embedding keeps its [V, D] layout; the untied head
`model.transformer.ff_out.weight` [V, D] is our `head/kernel` [D, V] transposed. Norm weights are
copied as they are.

File order (`tensor_specs`) is the upstream state-dict order: wte, blocks.0.{attn_norm, q_proj,
..., ff_out}, blocks.1..., ln_f, the head. The exporter reads leaf by leaf and writes each block in
place, so this order costs no memory.
"""

from __future__ import annotations

import dataclasses

from dynin_jax.model.config import ModelConfig
from dynin_jax.model.layers import LAYER_PARAMS

PREFIX = "model.transformer."
WTE, LN_F, HEAD = PREFIX + "wte.weight", PREFIX + "ln_f.weight", PREFIX + "ff_out.weight"
# Top-level extras of Dynin-Omni checkpoints that the backbone does not use (reported, skipped).
OPTIONAL_PREFIXES = ("video_token_merger.",)
NORMS = ("attn_norm", "ff_norm")

# our param path (as in model.PARAM_PATHS) of each per-layer name
LAYER_PATHS = {name: f"blocks/{name}/{'scale' if name in NORMS else 'kernel'}" for name in LAYER_PARAMS}
GLOBAL_PATHS = {WTE: "wte/embedding", LN_F: "ln_f/scale", HEAD: "head/kernel"}


def layer_key(name: str, layer: int) -> str:
    return f"{PREFIX}blocks.{layer}.{name}.weight"


@dataclasses.dataclass(frozen=True)
class TensorSpec:
    """One upstream tensor: its key, torch-layout shape, our param path and (per-layer) its layer."""

    key: str
    shape: tuple[int, ...]
    path: str
    layer: int | None = None

    @property
    def transposed(self) -> bool:
        """True for tensors stored transposed relative to ours (every Linear, incl. the head)."""
        return self.path.endswith("/kernel")


def layer_torch_shapes(cfg: ModelConfig) -> dict[str, tuple[int, ...]]:
    """Per-layer name -> [out, in] shape (norms [D])."""
    d, a, f = cfg.d_model, cfg.qkv_width, cfg.mlp_hidden
    return {"attn_norm": (d,), "q_proj": (a, d), "k_proj": (a, d), "v_proj": (a, d), "attn_out": (d, a),
            "ff_norm": (d,), "ff_proj": (f, d), "up_proj": (f, d), "ff_out": (d, f)}


def tensor_specs(cfg: ModelConfig, vocab_size: int | None = None) -> list[TensorSpec]:
    """All upstream tensors of a backbone, in file order. `vocab_size` defaults to cfg's."""
    v = cfg.vocab_size if vocab_size is None else vocab_size
    shapes = layer_torch_shapes(cfg)
    specs = [TensorSpec(WTE, (v, cfg.d_model), GLOBAL_PATHS[WTE])]
    for i in range(cfg.n_layers):
        specs += [TensorSpec(layer_key(name, i), shapes[name], LAYER_PATHS[name], i) for name in LAYER_PARAMS]
    specs += [TensorSpec(LN_F, (cfg.d_model,), GLOBAL_PATHS[LN_F]),
              TensorSpec(HEAD, (v, cfg.d_model), GLOBAL_PATHS[HEAD])]
    return specs


def is_optional_extra(key: str) -> bool:
    return key.startswith(OPTIONAL_PREFIXES)


def normalize_key(key: str) -> str:
    """Accepts state dicts saved from `LLaDAModel` (keys `transformer.*`) as well as from
    `LLaDAModelLM` (keys `model.transformer.*`)."""
    return "model." + key if key.startswith("transformer.") else key
