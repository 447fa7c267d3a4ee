"""AdamW with linear warm-up and cosine decay, global-norm clipping (SPEC §5)."""

from __future__ import annotations

import jax
import optax

from dynin_jax.train.config import OptimSection


def learning_rate_schedule(cfg: OptimSection) -> optax.Schedule:
    """lr(0) = 0, lr(warmup) = peak, lr(total) = peak * end_lr_ratio (decay_steps includes warm-up)."""
    return optax.warmup_cosine_decay_schedule(
        init_value=0.0, peak_value=cfg.peak_lr, warmup_steps=cfg.warmup_steps,
        decay_steps=cfg.total_steps, end_value=cfg.peak_lr * cfg.end_lr_ratio)


def decay_mask(params):
    """Weight decay on projection kernels and embeddings, not on norm scales (stacked norms are 2-D)."""
    return jax.tree_util.tree_map_with_path(
        lambda path, _: "scale" not in jax.tree_util.keystr(path), params)


def make_optimizer(cfg: OptimSection) -> optax.GradientTransformation:
    """Gradient accumulation happens in the loop (one jitted grad per objective layout), so this
    transformation sees the mean gradient of one optimizer update."""
    return optax.chain(
        optax.clip_by_global_norm(cfg.grad_clip),
        optax.adamw(learning_rate_schedule(cfg), b1=cfg.b1, b2=cfg.b2, eps=cfg.eps,
                    weight_decay=cfg.weight_decay, mask=decay_mask),
    )
