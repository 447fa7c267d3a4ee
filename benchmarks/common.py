"""Shared pieces of the training benchmarks: seq-length layouts, random batches, FLOP counts."""

from __future__ import annotations

import json
import sys
import time

import numpy as np

from dynin_jax.objectives import LayoutConfig, Objective, collate, make_layouts, serialize
from dynin_jax.tokens import Modality, TokenSpace


def layout_for_seq(seq: int, instruction_len: int = 64, action_len: int = 35) -> LayoutConfig:
    """PO (with goal) and WM come out exactly `seq` long; GP and TU (2 frames) a little shorter.

    PO = 1 + (n+2) + instr + (A+2) + (n+2) = 2n + instr + A + 7.
    """
    n = (seq - instruction_len - action_len - 7) // 2
    if n < 1:
        raise ValueError(f"seq={seq} too short for instruction_len={instruction_len}")
    return LayoutConfig(image_tokens=n, instruction_len=instruction_len, action_len=action_len,
                        tu_frames=2, po_goal=True)


def random_example(objective: Objective, cfg: LayoutConfig, space: TokenSpace, num_bins: int,
                   rng: np.random.Generator) -> dict:
    v0, v1 = space.range(Modality.VISION)
    img = lambda: rng.integers(v0, v1, cfg.image_tokens)  # noqa: E731
    text_hi = min(space.bos_id, 255 if space.name == "tiny" else space.bos_id)
    ex = {"instruction": rng.integers(1, text_hi, cfg.instruction_len - 2), "image": img(),
          "goal_image": img(), "next_image": img(), "frames": np.stack([img() for _ in range(cfg.tu_frames)]),
          "actions": rng.integers(space.action_start, space.action_start + num_bins, cfg.action_len),
          "action_norm": rng.uniform(-1, 1, cfg.action_len).astype(np.float32)}
    return ex


def random_batch(objective: Objective, layouts, cfg: LayoutConfig, space: TokenSpace, num_bins: int,
                 batch: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    items = [serialize(objective, random_example(objective, cfg, space, num_bins, rng), layouts[objective],
                       space, num_bins=num_bins) for _ in range(batch)]
    layout = layouts[objective]
    out = collate(items, action_len=layout.span("action").length if layout.has_span("action") else None)
    return {k: out[k] for k in ("tokens", "attn_mask", "action_norm", "action_norm_valid")}


def forward_flops(model_cfg, seq: int, target_len: int, vocab_slice: int) -> float:
    """Model FLOPs of one example's forward: full (non-causal) attention, head only on the target
    span restricted to its modality (what the loss computes)."""
    d, a, f, L = model_cfg.d_model, model_cfg.n_heads * model_cfg.head_dim, model_cfg.mlp_hidden, model_cfg.n_layers
    per_layer = 2 * seq * d * 3 * a + 4 * seq * seq * a + 2 * seq * a * d + 6 * seq * d * f
    return L * per_layer + 2 * target_len * d * vocab_slice


def median_ms(fn, args, repeats: int) -> float:
    """Median wall time (ms) of `fn(*args)` to completion over `repeats` calls, after one untimed call."""
    import jax
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def emit(row: dict) -> None:
    print(json.dumps(row), flush=True)
    sys.stdout.flush()


__all__ = ["layout_for_seq", "random_batch", "forward_flops", "emit", "median_ms", "make_layouts", "Objective"]
