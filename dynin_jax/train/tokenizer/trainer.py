"""Train a small MAGViT-v2 LFQ tokenizer: `python train.py --config configs/tokenizer_mjx.py`.

Loss = l1 |x - x_hat| + l2 (x - x_hat)^2 + commit * LFQ commitment + entropy * (per-sample entropy
- batch entropy), x in [-1, 1]; AdamW with warm-up + cosine. Every `run.eval_every` steps (and at
the end) the held-out images go through the inference path (uint8 -> ids -> uint8) for PSNR,
SSIM, codebook usage and perplexity. Metrics go to `workdir/metrics.jsonl`; checkpoints to
`workdir/checkpoints/<step>/` (params, opt_state, meta), readable by `load_tokenizer(workdir)`.
"""

from __future__ import annotations

import functools
import logging
import os
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np
import optax

from dynin_jax.io.checkpoint import Checkpointer
from dynin_jax.tokenizers.vision import lfq, magvit
from dynin_jax.tokenizers.vision.checkpoint_io import tokenizer_meta
from dynin_jax.tokenizers.vision.image_metrics import psnr, ssim
from dynin_jax.tokenizers.vision.magvit_config import MagvitConfig
from dynin_jax.train.skeleton import Cadence, Loop, Progress, Tick, restore_or_init
from dynin_jax.train.tokenizer.config import LossSection, OptimSection, TokenizerTrainConfig, from_dict
from dynin_jax.train.tokenizer.image_sources import ImageSource, heldout_images, make_image_source

log = logging.getLogger("dynin_jax.tokenizer")


def make_optimizer(cfg: OptimSection) -> optax.GradientTransformation:
    lr = optax.warmup_cosine_decay_schedule(0.0, cfg.peak_lr, cfg.warmup_steps, cfg.total_steps,
                                            cfg.peak_lr * cfg.end_lr_ratio)
    # no weight decay on biases and GroupNorm affine params (all 1-D)
    mask = lambda params: jax.tree.map(lambda x: x.ndim > 1, params)  # noqa: E731
    return optax.chain(optax.clip_by_global_norm(cfg.grad_clip),
                       optax.adamw(lr, b1=cfg.b1, b2=cfg.b2, eps=cfg.eps, weight_decay=cfg.weight_decay,
                                   mask=mask))


def loss_fn(params, images_uint8, mcfg: MagvitConfig, lcfg: LossSection):
    """images: uint8[B, H, W, 3] -> (total loss, (metrics dict, code indices int32[B, h, w]))."""
    x = magvit.images_to_unit(images_uint8)
    x_hat, z, idx = magvit.autoencode(params, x, mcfg)
    err = x_hat - x
    l1, l2 = jnp.mean(jnp.abs(err)), jnp.mean(err * err)
    q = lfq.lfq_losses(z, entropy_mode=lcfg.entropy_mode, max_entropy_tokens=lcfg.entropy_max_tokens,
                       temperature=lcfg.entropy_temperature)
    total = lcfg.l1 * l1 + lcfg.l2 * l2 + lcfg.commit * q["commit"] + lcfg.entropy * q["entropy"]
    # PSNR of the float reconstruction on the [0, 255] scale (training-batch estimate)
    mse255 = jnp.mean(jnp.square(jnp.clip(x_hat, -1, 1) - x)) * 127.5 ** 2
    metrics = {"loss": total, "l1": l1, "l2": l2, "psnr_batch": 10 * jnp.log10(255.0 ** 2 / mse255),
               **{f"lfq_{k}": v for k, v in q.items()}}
    return total, (metrics, idx)


_global_norm = getattr(getattr(optax, "tree", None), "norm", None) or optax.global_norm


def make_train_step(tx, mcfg: MagvitConfig, lcfg: LossSection):
    """(params, opt_state, counts int32[2^bits], images) -> (params, opt_state, counts, metrics)."""

    @functools.partial(jax.jit, donate_argnums=(0, 1, 2))
    def step(params, opt_state, counts, images):
        (_, (metrics, idx)), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, images, mcfg, lcfg)
        updates, opt_state = tx.update(grads, opt_state, params)
        params = optax.apply_updates(params, updates)
        metrics["grad_norm"] = _global_norm(grads)
        counts = counts.at[idx.reshape(-1)].add(1)
        return params, opt_state, counts, metrics

    return step


def evaluate(params, mcfg: MagvitConfig, images: np.ndarray, *, batch: int = 64) -> dict[str, float]:
    """Held-out images through encode -> decode (uint8): PSNR, SSIM, code usage and perplexity."""
    recons, codes = [], []
    for i in range(0, len(images), batch):
        chunk = images[i:i + batch]
        r, ids = magvit.reconstruct(params, chunk, mcfg, vision_start=0)
        recons.append(np.asarray(r))
        codes.append(np.asarray(ids))
    recon, codes = np.concatenate(recons), np.concatenate(codes)
    out = {"psnr": float(np.mean(psnr(images, recon)))}
    if min(images.shape[1:3]) >= 11:
        out["ssim"] = float(np.mean(ssim(images, recon)))
    out.update(lfq.codebook_usage(codes, mcfg.bits))
    return out


def _usage_from_counts(counts: np.ndarray) -> dict[str, float]:
    total = counts.sum()
    if total == 0:
        return {}
    p = counts[counts > 0] / total
    return {"train_usage": float((counts > 0).mean()), "train_perplexity": float(np.exp(-(p * np.log(p)).sum()))}


class _TokenizerSteps:
    """Params, optimizer state and code counts of a run, with the loop skeleton's step / row / save."""

    def __init__(self, cfg: TokenizerTrainConfig, tx, params, opt_state, source: ImageSource, heldout: np.ndarray,
                 data_name: str):
        self.cfg, self.mcfg, self.space = cfg, cfg.magvit_config(), cfg.token_space()
        self.params, self.opt_state = params, opt_state
        self.source, self.heldout, self.data_name = source, heldout, data_name
        self.train_step = make_train_step(tx, self.mcfg, cfg.loss)
        self.counts = jnp.zeros((self.mcfg.codebook_size,), jnp.int32)
        self.rows: list[dict] = []  # per-step metrics since the last logged row
        self.last_eval: dict[str, float] = {}

    def step(self, i: int) -> None:
        self.params, self.opt_state, self.counts, m = self.train_step(self.params, self.opt_state, self.counts,
                                                                      jnp.asarray(self.source(i)))
        self.rows.append(m)

    def row(self, tick: Tick) -> dict[str, Any] | None:
        """The window's means every log step; the held-out eval every run.eval_every steps and at the end."""
        r, row = self.cfg.run, {}
        if tick.log:
            host, self.rows = jax.device_get(self.rows), []
            row = {k: float(np.mean([m[k] for m in host])) for k in host[0]}
            if not np.isfinite(row["loss"]):
                raise FloatingPointError(f"non-finite tokenizer loss at step {tick.step}: {row}")
            row.update(_usage_from_counts(np.asarray(self.counts)))
            self.counts = jnp.zeros_like(self.counts)
            dt = tick.step_time_s()
            row.update(step_time_s=dt, images_per_s=self.cfg.data.batch_size / max(dt, 1e-9),
                       elapsed_s=tick.elapsed_s())
        if tick.step % r.eval_every == 0 or tick.done:
            self.last_eval = evaluate(self.params, self.mcfg, self.heldout, batch=r.eval_batch)
            row.update({f"eval/{k}": v for k, v in self.last_eval.items()})
        return row or None

    def save(self, ckpt: Checkpointer, step: int) -> None:
        meta = tokenizer_meta(self.mcfg, self.space, step, train_config=self.cfg.to_dict(), eval=self.last_eval,
                              data={"source": self.data_name, "image_size": self.cfg.data.image_size})
        ckpt.save(step, self.params, self.opt_state, meta)


def _postfix(row: dict[str, Any]) -> dict[str, str]:
    return {k: f"{row[k]:.3f}" for k in ("loss", "psnr_batch", "eval/psnr") if k in row}


def run(cfg: TokenizerTrainConfig | Mapping[str, Any], workdir: str, *, image_source: ImageSource | None = None,
        heldout: np.ndarray | None = None) -> dict[str, Any]:
    """Train (or resume) until `run.max_steps` or `run.time_limit_s`; returns the last metrics row
    (with the final held-out eval under `eval/*`). image_source / heldout replace the `data` section's
    (the LIBERO recipe passes its demo frames)."""
    if not isinstance(cfg, TokenizerTrainConfig):
        cfg = from_dict(cfg)
    mcfg, d, r = cfg.magvit_config(), cfg.data, cfg.run
    os.makedirs(workdir, exist_ok=True)
    source = image_source or make_image_source(d.source, batch_size=d.batch_size, image_size=d.image_size,
                                               seed=d.seed, reach_episodes=d.reach_episodes,
                                               frames_path=d.frames_path, heldout_every=d.heldout_every)
    if heldout is None:
        heldout = heldout_images(d.source, num=d.heldout_size, image_size=d.image_size, seed=d.seed,
                                 frames_path=d.frames_path, heldout_every=d.heldout_every)
    heldout = np.asarray(heldout)
    magvit.check_images(heldout, mcfg)

    tx = make_optimizer(cfg.optim)
    ckpt = Checkpointer(os.path.join(workdir, "checkpoints"), keep=r.keep)
    params, opt_state, start = restore_or_init(
        ckpt, tx, lambda: jax.device_put(magvit.init_params(mcfg, jax.random.key(r.seed))),
        lambda: magvit.abstract_params(mcfg), "tokenizer training")
    log.info("tokenizer %s: %.2fM params, %d tokens per %dx%d image", mcfg, magvit.count_params(params) / 1e6,
             mcfg.num_tokens(d.image_size, d.image_size), d.image_size, d.image_size)
    steps = _TokenizerSteps(cfg, tx, params, opt_state, source, heldout,
                            d.source if image_source is None else "custom")
    loop = Loop(workdir, Cadence(r.max_steps, r.log_every, r.save_every, time_limit_s=r.time_limit_s,
                                 log_on_stop=True),
                start=start, tensorboard=r.tensorboard,
                progress=Progress("tokenizer", "step", _postfix) if r.progress else None)
    return loop.run(steps.step, steps.row, lambda step: steps.save(ckpt, step), close=(ckpt.close,))
