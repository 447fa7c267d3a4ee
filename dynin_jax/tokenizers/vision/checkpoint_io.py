"""Tokenizer checkpoints on disk, and `load_tokenizer` for the main trainer.

A tokenizer checkpoint is an Orbax step directory `<dir>/<step>/` with items `params` (the MAGViT
params tree), `meta` (JSON: kind, MagvitConfig, TokenSpace, provenance, eval numbers) and, for
trained ones, `opt_state`. `import_magvit` writes step 0 of a new directory; the LFQ trainer writes
`<workdir>/checkpoints/<step>/` through `dynin_jax.io.checkpoint.Checkpointer`.

    encode, decode, info = load_tokenizer("runs/tok/checkpoints", space=space)
    ids = encode(images_uint8)          # [..., H, W, 3] -> int32[..., N] global vision ids
    images = decode(ids)                # [..., N] -> uint8[..., H, W, 3] (square grid by default)
"""

from __future__ import annotations

import os
from typing import Any, Callable

import numpy as np

from dynin_jax.io.checkpoint import Checkpointer, CheckpointError, resolve_weights_path
from dynin_jax.tokenizers.vision import magvit
from dynin_jax.tokenizers.vision.magvit_config import MagvitConfig
from dynin_jax.tokens import TokenSpace

KIND = "magvit_lfq_tokenizer"
FORMAT_VERSION = 1


def tokenizer_meta(cfg: MagvitConfig, space: TokenSpace, step: int, **extra) -> dict[str, Any]:
    check_space(cfg, space)
    return {"kind": KIND, "format_version": FORMAT_VERSION, "magvit_config": cfg.to_dict(),
            "token_space": space.to_dict(), "step": int(step), **extra}


def check_space(cfg: MagvitConfig, space: TokenSpace) -> None:
    if space.vision_size < cfg.codebook_size:
        raise ValueError(f"token space {space.name!r} has vision_size={space.vision_size} < "
                         f"{cfg.codebook_size} codes of a {cfg.bits}-bit LFQ tokenizer")


def save_params_checkpoint(directory: str, step: int, params, cfg: MagvitConfig, space: TokenSpace,
                           extra_meta: dict | None = None) -> dict[str, Any]:
    """Write params + meta (no optimizer state) as step `step` of `directory`; returns the meta."""
    import orbax.checkpoint as ocp

    directory = os.path.abspath(directory)
    if os.path.isdir(os.path.join(directory, str(step))):
        raise FileExistsError(f"{directory}/{step} already exists; remove it or pick another out_dir")
    meta = tokenizer_meta(cfg, space, step, **(extra_meta or {}))
    mngr = ocp.CheckpointManager(directory, options=ocp.CheckpointManagerOptions(create=True))
    try:
        mngr.save(step, args=ocp.args.Composite(params=ocp.args.StandardSave(params),
                                                meta=ocp.args.JsonSave(meta)))
        mngr.wait_until_finished()
    finally:
        mngr.close()
    return meta


def resolve_tokenizer_path(path: str) -> tuple[str, int]:
    """A run workdir (holding checkpoints/), a checkpoint directory or one step directory ->
    (checkpoint directory, step); the latest step when none is named."""
    path = os.path.abspath(path)
    if os.path.isdir(os.path.join(path, "checkpoints")) and not os.path.exists(
            os.path.join(path, "_CHECKPOINT_METADATA")):
        path = os.path.join(path, "checkpoints")
    return resolve_weights_path(path)


def restore_tokenizer(path: str, *, dtype: str | None = None):
    """-> (params, MagvitConfig, meta) of a tokenizer checkpoint (see `resolve_tokenizer_path`)."""
    directory, step = resolve_tokenizer_path(path)
    ckpt = Checkpointer(directory)
    try:
        meta = ckpt.read_meta(step)
        if meta.get("kind") != KIND:
            raise CheckpointError(f"{directory}/{step} is not a vision tokenizer checkpoint "
                                  f"(meta kind {meta.get('kind')!r}, expected {KIND!r})")
        cfg = MagvitConfig.from_dict(meta["magvit_config"])
        if dtype is not None:
            cfg = cfg.replace(dtype=dtype)
        params, _, _ = ckpt.restore(step, magvit.abstract_params(cfg))
    finally:
        ckpt.close()
    return params, cfg, meta


def _batched(fn: Callable, x: np.ndarray, batch_size: int) -> np.ndarray:
    """Apply `fn` to chunks of x's first axis, padded to a power of two <= batch_size, so calls with
    varying batch sizes compile at most log2(batch_size) + 1 shapes."""
    batch_size = min(batch_size, 1 << max(0, int(x.shape[0]) - 1).bit_length())
    outs = []
    for i in range(0, x.shape[0], batch_size):
        chunk = x[i:i + batch_size]
        n = chunk.shape[0]
        if n < batch_size:
            chunk = np.concatenate([chunk, np.repeat(chunk[-1:], batch_size - n, 0)])
        outs.append(np.asarray(fn(chunk))[:n])
    return np.concatenate(outs) if outs else np.zeros((0,), np.int32)


def load_tokenizer(checkpoint_dir: str, *, space: TokenSpace | None = None, dtype: str | None = None,
                   batch_size: int = 32):
    """Frozen tokenizer from a checkpoint -> (encode_fn, decode_fn, info).

      encode_fn(images uint8[..., H, W, 3]) -> int32[..., (H/f)*(W/f)] global ids of `space`
      decode_fn(ids int[..., N], grid=None) -> uint8[..., H, W, 3]
      info: config, space, vision_start, codebook_size, downsample, num_tokens(h, w), step, meta,
        params and `tokenizer` (a MagvitTokenizer, for jitted use inside other functions).

    `space` defaults to the one stored with the checkpoint; `dtype="bfloat16"` runs the networks
    in bf16 (GPU; a few codes near zero may flip sign relative to float32).
    """
    params, cfg, meta = restore_tokenizer(checkpoint_dir, dtype=dtype)
    space = space or TokenSpace.from_dict(meta["token_space"])
    check_space(cfg, space)
    tok = magvit.MagvitTokenizer(cfg, space.vision_start)
    batch_size = int(batch_size)
    if batch_size <= 0:
        raise ValueError(f"batch_size={batch_size} must be > 0")

    def encode_fn(images) -> np.ndarray:
        images = np.asarray(images)
        if images.ndim < 3:
            raise ValueError(f"images must be uint8[..., H, W, 3], got shape {list(images.shape)}")
        lead, hwc = images.shape[:-3], images.shape[-3:]
        flat = images.reshape((-1,) + hwc)
        magvit.check_images(flat, cfg)
        out = _batched(lambda x: tok.encode(params, x), flat, batch_size)
        return out.reshape(lead + (cfg.num_tokens(*hwc[:2]),)).astype(np.int32)

    def decode_fn(ids, grid=None) -> np.ndarray:
        ids = np.asarray(ids)
        if ids.ndim < 1:
            raise ValueError("ids must be int[..., N]")
        lead, n = ids.shape[:-1], ids.shape[-1]
        h, w = magvit.token_grid(n, grid)
        out = _batched(lambda x: tok.decode(params, x, grid=(h, w)), ids.reshape(-1, n), batch_size)
        f = cfg.downsample
        return out.reshape(lead + (h * f, w * f, cfg.in_channels))

    info = {"config": cfg, "space": space, "vision_start": space.vision_start,
            "codebook_size": cfg.codebook_size, "downsample": cfg.downsample,
            "num_tokens": cfg.num_tokens, "step": int(meta.get("step", 0)), "meta": meta,
            "params": params, "tokenizer": tok}
    return encode_fn, decode_fn, info


class CheckpointVisionTokenizer:
    """A trained tokenizer checkpoint directory as the policy's vision tokenizer (+ decode):
    `num_tokens(h, w)`, `encode(uint8[N, H, W, 3]) -> int32[N, n]`, `decode(ids, h, w) -> uint8[N, H, W, 3]`."""

    def __init__(self, path: str, space: TokenSpace | None = None, **load_kw):
        self.path = path
        self._encode, self._decode, self.info = load_tokenizer(path, space=space, **load_kw)

    def num_tokens(self, height: int, width: int) -> int:
        return int(self.info["num_tokens"](height, width))

    def encode(self, images) -> np.ndarray:
        return self._encode(images)

    def decode(self, tokens, height: int | None = None, width: int | None = None) -> np.ndarray:
        return self._decode(tokens)
