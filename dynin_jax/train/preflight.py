"""Checks of a policy training run before any work (train.py, the LIBERO recipe's train stage): the files its
config names and its mesh and batch against the devices. The values themselves are checked when the config is
built (train/config.py); a checkpoint's stored config goes through those checks only, since its files may be
gone by the time a policy is loaded from it.
"""

from __future__ import annotations

import math
import os

from dynin_jax.io.config import ConfigError
from dynin_jax.train.config import TrainConfig
from dynin_jax.train.sharding import mesh_shape


def check_files(cfg: TrainConfig) -> None:
    """ConfigError naming the field unless every file or directory the run reads exists."""
    d = cfg.data
    if d.text_tokenizer != "byte" and not os.path.isfile(d.text_tokenizer):
        raise ConfigError(f"data.text_tokenizer={d.text_tokenizer!r}: no such file (expected 'byte' or a "
                          "Hugging Face tokenizer.json)")
    if d.vision_tokenizer != "color_grid" and not os.path.exists(d.vision_tokenizer):
        raise ConfigError(f"data.vision_tokenizer={d.vision_tokenizer!r}: no such tokenizer checkpoint (train "
                          "one with configs/tokenizer_mjx.py or import MAGViT-v2 weights), or use 'color_grid'")
    if d.vision_token_cache and not os.path.isfile(d.vision_token_cache):
        raise ConfigError(f"data.vision_token_cache={d.vision_token_cache!r}: no such file")
    if d.source == "mcap" and d.num_episodes == 0 and not os.path.isdir(d.path):
        raise ConfigError(f"data.path={d.path!r}: no such shard directory (convert OXE with "
                          "python -m dynin_jax.data.convert --out DIR)")
    if cfg.run.init_weights_from and not os.path.exists(cfg.run.init_weights_from):
        raise ConfigError(f"run.init_weights_from={cfg.run.init_weights_from!r}: no such checkpoint directory")


def check_devices(cfg: TrainConfig, num_devices: int) -> tuple[int, int, int]:
    """The mesh shape (data, fsdp, tensor) on `num_devices`; ConfigError unless the mesh fits them and
    data.batch_size (global) splits evenly over data x fsdp."""
    try:
        shape = mesh_shape(cfg.mesh, num_devices)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    shards = math.prod(shape[:2])
    if cfg.data.batch_size % shards:
        raise ConfigError(f"data.batch_size={cfg.data.batch_size} must be divisible by the mesh's data*fsdp="
                          f"{shards} ({num_devices} devices, mesh data/fsdp/tensor={list(shape)})")
    return shape
