"""The recipe's tokenizer stage: the color-grid tokenizer scored on held-out frames, or an LFQ tokenizer
trained on demo frames (train/tokenizer/, resumable, cut by the invocation's time limit)."""

from __future__ import annotations

import copy
import os
from typing import TYPE_CHECKING

import numpy as np

from dynin_jax.io import checkpoint as io_checkpoint
from dynin_jax.recipes.demos import frame_pool
from dynin_jax.tokenizers.vision import ColorGridTokenizer
from dynin_jax.tokenizers.vision.image_metrics import psnr, ssim
from dynin_jax.tokens import TokenSpace
from dynin_jax.train.tokenizer import trainer as tokenizer_trainer

if TYPE_CHECKING:
    from dynin_jax.recipes.libero import Recipe


def run(r: Recipe) -> tuple[bool, dict, list[str]]:
    """-> (done, summary, outputs): tokens per image and held-out PSNR / SSIM."""
    t = r.cfg["tokenizer"]
    tcfg = t["config"]
    size = int(r.cfg["train"]["data"]["image_size"])
    if t["kind"] == "color_grid":
        grid = ColorGridTokenizer(TokenSpace.by_name(r.cfg["train"]["tokens"]["space"]), patch=int(t["patch"]))
        held = frame_pool(r.heldout_paths() or r.train_paths(), stride=7, size=size,
                          max_frames=int(t["heldout_frames"]))
        rec = grid.decode(grid.encode(held), size, size)
        summary = {"kind": "color_grid", "patch": int(t["patch"]), "tokens_per_image": grid.num_tokens(size, size),
                   "eval": {"psnr": float(psnr(rec, held).mean()), "ssim": float(ssim(rec, held).mean())}}
        return True, summary, []
    if int(tcfg["data"]["image_size"]) != size:
        raise ValueError(f"tokenizer.config.data.image_size={tcfg['data']['image_size']} != "
                         f"train.data.image_size={size}")
    frames = frame_pool(r.train_paths(), stride=int(t["frame_stride"]), max_frames=int(t["max_frames"]),
                        size=size, seed=int(tcfg["data"]["seed"]))
    held = frame_pool(r.heldout_paths() or r.train_paths(), stride=7, size=size,
                      max_frames=int(t["heldout_frames"]), seed=1)
    bs, seed = int(tcfg["data"]["batch_size"]), int(tcfg["data"]["seed"])

    def source(step: int):
        return frames[np.random.default_rng([seed, step]).integers(0, len(frames), bs)]

    cfg = copy.deepcopy(tcfg)
    own = float(cfg["run"].get("time_limit_s") or 0.0)
    budget_cut = r.remaining_s() < (own if own > 0 else float("inf"))
    if budget_cut:
        cfg["run"]["time_limit_s"] = max(r.remaining_s() - 30.0, 1.0)
    last = tokenizer_trainer.run(cfg, r.tokenizer_dir, image_source=source, heldout=held)
    step = r.latest_step(os.path.join(r.tokenizer_dir, "checkpoints"))
    if step is None or (budget_cut and step < int(cfg["run"]["max_steps"])):
        r.notes["tokenizer"] = f"time limit: tokenizer at step {step}"
        return False, {}, []
    summary = {"kind": "lfq", "step": int(step), "frames": int(len(frames)), "heldout_frames": int(len(held)),
               "eval": {k[5:]: v for k, v in last.items() if k.startswith("eval/")},
               "tokens_per_image": (size // int(tcfg["model"]["downsample"])) ** 2}
    outs = [os.path.join(r.tokenizer_dir, "checkpoints", str(step)),
            os.path.join(r.tokenizer_dir, "metrics.jsonl")]
    return True, summary, outs
