"""Shared helpers of the conversion tests: checkpoints written with the trainer's Checkpointer,
hand-made Hugging Face directories, flat param dicts."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import os

import jax
import numpy as np
from safetensors.numpy import save_file

from dynin_jax import model as model_lib
from dynin_jax.convert import keymap
from dynin_jax.io.checkpoint import Checkpointer
from dynin_jax.model.layers import LAYER_PARAMS
from dynin_jax.tokens import TokenSpace

ROOT = os.path.join(os.path.dirname(__file__), "..", "..")
ACTION_STATS = {"synthetic_reach": {"low": [-1.0] * 7, "high": [1.0] * 7, "gripper_dims": [6]}}


def flat_params(params) -> dict[str, np.ndarray]:
    """param path ('blocks/q_proj/kernel') -> numpy array."""
    out = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]:
        names = [str(getattr(p, "key", getattr(p, "name", p))) for p in path]
        names = names[:-1] if names[-1] == "value" else names
        out["/".join(names)] = np.asarray(leaf)
    return out


def make_checkpoint(directory: str, preset: str = "tiny", *, step: int = 3, seed: int = 0,
                    space: TokenSpace | None = None, config: dict | None = None, **overrides):
    """Random-weight checkpoint saved by the trainer's Checkpointer. Returns (cfg, graphdef, params)."""
    space = space or TokenSpace.tiny()
    cfg = model_lib.ModelConfig.preset(preset, space.total, **overrides)
    graphdef, params = model_lib.init(cfg, jax.random.key(seed))
    meta = {"step": step, "micro_step": step, "config": config or {"data": {"text_tokenizer": "byte"}},
            "token_space": space.to_dict(), "model_config": dataclasses.asdict(cfg),
            "action_stats": ACTION_STATS}
    ck = Checkpointer(directory)
    ck.save(step, params, {"count": np.zeros((), np.int32)}, meta)
    ck.close()
    return cfg, graphdef, params


def torch_state(cfg, params: dict[str, np.ndarray], vocab: int | None = None) -> dict[str, np.ndarray]:
    """Upstream state dict (numpy, [out, in]) of flat params, independent of the exporter; wte and
    the head cut to the first `vocab` rows."""
    v = vocab or cfg.vocab_size
    state = {keymap.WTE: params["wte/embedding"][:v], keymap.LN_F: params["ln_f/scale"],
             keymap.HEAD: np.ascontiguousarray(params["head/kernel"].T[:v])}
    for name in LAYER_PARAMS:
        stacked = params[keymap.LAYER_PATHS[name]]
        for i in range(cfg.n_layers):
            w = stacked[i]
            state[f"model.transformer.blocks.{i}.{name}.weight"] = np.ascontiguousarray(w.T if w.ndim == 2 else w)
    return state


def llada_config_json(cfg, vocab: int, **extra) -> dict:
    """An upstream-style config.json (no dynin_jax section)."""
    d = {"model_type": "llada", "architectures": ["LLaDAModelLM"], "d_model": cfg.d_model,
         "n_layers": cfg.n_layers, "n_heads": cfg.n_heads, "n_kv_heads": cfg.n_heads,
         "mlp_hidden_size": cfg.mlp_hidden, "rope_theta": cfg.rope_theta, "rms_norm_eps": 1e-5,
         "max_sequence_length": cfg.max_seq_len, "vocab_size": vocab, "embedding_size": vocab,
         "block_type": "llama", "activation_type": "silu", "layer_norm_type": "rms", "include_bias": False,
         "weight_tying": False, "mask_token_id": 260}
    d.update(extra)
    return d


def write_hf_dir(directory: str, state: dict[str, np.ndarray], config: dict | None, *, shards: int = 2) -> None:
    """HF directory with `shards` safetensors files and an index (shards=1: one model.safetensors)."""
    os.makedirs(directory, exist_ok=True)
    if config is not None:
        with open(os.path.join(directory, "config.json"), "w") as f:
            json.dump(config, f)
    keys = list(state)
    if shards == 1:
        save_file(state, os.path.join(directory, "model.safetensors"), metadata={"format": "pt"})
        return
    weight_map = {}
    for k in range(shards):
        name = f"model-{k + 1:05d}-of-{shards:05d}.safetensors"
        part = {key: state[key] for key in keys[k::shards]}
        save_file(part, os.path.join(directory, name), metadata={"format": "pt"})
        weight_map.update({key: name for key in part})
    with open(os.path.join(directory, "model.safetensors.index.json"), "w") as f:
        json.dump({"metadata": {"total_size": sum(v.nbytes for v in state.values())}, "weight_map": weight_map}, f)


def load_stage1_tiny() -> dict:
    spec = importlib.util.spec_from_file_location("stage1_for_convert", os.path.join(ROOT, "configs", "stage1_oxe.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.get_config("tiny,data=synthetic").to_dict()
