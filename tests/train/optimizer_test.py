"""Learning-rate schedule against the closed form; weight-decay mask."""

import math

import jax.numpy as jnp
import numpy as np

from dynin_jax.train.config import OptimSection
from dynin_jax.train.optimizer import decay_mask, learning_rate_schedule


def reference_lr(step, peak, warmup, total, end_ratio):
    if step < warmup:
        return peak * step / warmup
    frac = min((step - warmup) / (total - warmup), 1.0)
    end = peak * end_ratio
    return end + (peak - end) * 0.5 * (1 + math.cos(math.pi * frac))


def test_warmup_cosine_matches_closed_form():
    cfg = OptimSection(peak_lr=2e-5, warmup_steps=40, total_steps=218, end_lr_ratio=0.1)
    sched = learning_rate_schedule(cfg)
    for step in [0, 1, 20, 40, 41, 100, 217, 218, 300]:
        np.testing.assert_allclose(float(sched(step)), reference_lr(step, 2e-5, 40, 218, 0.1),
                                   rtol=1e-5, atol=1e-12)


def test_decay_mask_skips_norm_scales():
    params = {"wte": {"embedding": jnp.zeros((4, 2))}, "blocks": {"attn_norm": {"scale": jnp.ones((2, 2))},
                                                                  "q_proj": {"kernel": jnp.zeros((2, 2, 2))}}}
    m = decay_mask(params)
    assert m["wte"]["embedding"] and m["blocks"]["q_proj"]["kernel"]
    assert not m["blocks"]["attn_norm"]["scale"]
