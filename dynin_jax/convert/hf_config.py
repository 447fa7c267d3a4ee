"""`config.json` in the LLaDA format (upstream_architecture.md §1.1), plus a `dynin_jax` section.

Written fields follow `GSAI-ML/LLaDA-8B-Instruct: config.json`; `vocab_size` and `embedding_size`
are the rows of the exported embedding (the whole token space), `llm_vocab_size` / `codebook_size`
as in the Dynin-Omni / MMaDA configs. The `dynin_jax` section holds our token space and model
config so that `from_torch` restores them exactly.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from dynin_jax.model.config import ModelConfig
from dynin_jax.tokens import TokenSpace

FORMAT_VERSION = 1
TORCH_DTYPES = {"bf16": "bfloat16", "fp32": "float32"}

# Upstream settings this backbone implements: (field, accepted values, default when absent).
_REQUIRED_SETTINGS = (
    ("block_type", ("llama",), "llama"),
    ("activation_type", ("silu",), "silu"),
    ("layer_norm_type", ("rms",), "rms"),
    ("include_bias", (False,), False),
    ("include_qkv_bias", (False,), False),
    ("bias_for_layer_norm", (False, None), None),
    ("layer_norm_with_affine", (True,), True),
    ("attention_layer_norm", (False,), False),
    ("alibi", (False,), False),
    ("rope", (True,), True),
    ("scale_logits", (False,), False),
    ("input_emb_norm", (False,), False),
    ("multi_query_attention", (False, None), None),
    ("block_group_size", (1,), 1),
)


def llada_config(cfg: ModelConfig, space: TokenSpace, *, torch_dtype: str,
                 extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """The config.json dict of an exported backbone (`torch_dtype` 'bfloat16' or 'float32')."""
    out: dict[str, Any] = {
        "model_type": "llada", "architectures": ["LLaDAModelLM"],
        "d_model": cfg.d_model, "n_layers": cfg.n_layers, "n_heads": cfg.n_heads, "n_kv_heads": cfg.n_heads,
        "head_dim": cfg.head_dim, "mlp_hidden_size": cfg.mlp_hidden, "mlp_ratio": 4,
        "max_sequence_length": cfg.max_seq_len, "rope_theta": float(cfg.rope_theta),
        "rms_norm_eps": float(cfg.rms_eps), "vocab_size": space.total, "embedding_size": space.total,
        "llm_vocab_size": space.text_size, "codebook_size": space.vision_size,
        "mask_token_id": space.mask_id, "bos_token_id": space.bos_id, "eos_token_id": space.eos_id,
        "pad_token_id": space.pad_id, "weight_tying": False, "rope_full_precision": True,
        "flash_attention": False, "attention_dropout": 0.0, "residual_dropout": 0.0,
        "embedding_dropout": 0.0, "init_fn": "mitchell", "init_std": float(cfg.init_std),
        "precision": "amp_bf16", "use_cache": False, "torch_dtype": torch_dtype,
    }
    out.update({k: default for k, _, default in _REQUIRED_SETTINGS if default is not None})
    out["dynin_jax"] = {"format_version": FORMAT_VERSION, "token_space": space.to_dict(),
                        "model_config": dataclasses.asdict(cfg), **(extra or {})}
    return out


def unsupported_settings(config: dict[str, Any]) -> list[str]:
    """Upstream options this backbone does not implement, as readable problems."""
    problems = []
    for field, ok, default in _REQUIRED_SETTINGS:
        v = config.get(field, default)
        if v not in ok:
            problems.append(f"config.json {field}={v!r} is not supported (expected {' or '.join(map(repr, ok))})")
    n_heads, n_kv = config.get("n_heads"), config.get("n_kv_heads")
    if n_kv not in (None, n_heads):
        problems.append(f"config.json n_kv_heads={n_kv} differs from n_heads={n_heads}: grouped-query "
                        "attention is not supported")
    return problems


def sizes_from_llada(config: dict[str, Any]) -> tuple[dict[str, Any], list[str]]:
    """ModelConfig size fields (without vocab_size) from an upstream config.json, plus problems."""
    problems = [f"config.json lacks {k}" for k in ("d_model", "n_layers", "n_heads") if k not in config]
    if problems:
        return {}, problems
    d, n = int(config["d_model"]), int(config["n_heads"])
    head_dim = config.get("head_dim")
    if head_dim is None:
        if d % n:
            problems.append(f"config.json d_model={d} is not a multiple of n_heads={n} and head_dim is absent")
        head_dim = d // n
    mlp = config.get("mlp_hidden_size") or int(config.get("mlp_ratio", 4)) * d
    sizes = dict(d_model=d, n_layers=int(config["n_layers"]), n_heads=n, head_dim=int(head_dim),
                 mlp_hidden=int(mlp), rope_theta=float(config.get("rope_theta", 10000.0)),
                 rms_eps=float(config.get("rms_norm_eps", 1e-5)),
                 max_seq_len=int(config.get("max_sequence_length", 4096)))
    return sizes, problems


def size_mismatches(sizes: dict[str, Any], cfg: ModelConfig, what: str) -> list[str]:
    return [f"config.json gives {k}={v}, {what} has {k}={getattr(cfg, k)}"
            for k, v in sizes.items() if getattr(cfg, k) != v]
