"""PPO for the remasking controller (paper §4.3.3, SPEC §8): GAE, the clipped surrogate, a value head,
minibatch epochs; KL and clip-fraction diagnostics. Only controller parameters are optimized: the
recorded features come from the frozen backbone (under stop_gradient), so the backbone and the
tokenizers never see a gradient.

Data (`Transitions`-like dict of numpy arrays, one row per RL step = one controller decision):
  features f[N, T, F], masked bool[N, T], count int32[N], order int32[N, T] (the decision),
  old_log_prob f32[N], advantages f32[N], returns f32[N], old_value f32[N].

    tx = make_optimizer(cfg)
    step = make_update_step(cfg, tx)
    params, opt_state, metrics = ppo_update(params, opt_state, data, key, cfg=cfg, update_step=step)
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np
import optax

from dynin_jax.inference import controller as ctl

_global_norm = getattr(getattr(optax, "tree", None), "norm", None) or optax.global_norm


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """lr: Adam step size; clip_eps: ratio clip; epochs / minibatch_size: passes over each rollout;
    gae_lambda; value_coef, entropy_coef: loss weights; value_clip: PPO value clipping (0 = off);
    max_grad_norm; normalize_advantages; target_kl: stop the epochs early once the mean approximate
    KL of an epoch exceeds it (0 = never)."""

    lr: float = 3e-4
    clip_eps: float = 0.2
    epochs: int = 4
    minibatch_size: int = 256
    gae_lambda: float = 0.95
    value_coef: float = 0.5
    entropy_coef: float = 0.0
    value_clip: float = 0.0
    max_grad_norm: float = 0.5
    normalize_advantages: bool = True
    target_kl: float = 0.0

    def __post_init__(self):
        if self.epochs < 1 or self.minibatch_size < 1:
            raise ValueError(f"ppo.epochs={self.epochs} and ppo.minibatch_size={self.minibatch_size} must be >= 1")
        if not 0.0 < self.clip_eps < 1.0:
            raise ValueError(f"ppo.clip_eps={self.clip_eps} must be in (0, 1)")
        if not 0.0 <= self.gae_lambda <= 1.0:
            raise ValueError(f"ppo.gae_lambda={self.gae_lambda} must be in [0, 1]")
        if self.lr <= 0:
            raise ValueError(f"ppo.lr={self.lr} must be > 0")


@functools.partial(jax.jit, static_argnames="lam")
def gae(rewards, values, discounts, dones, lam: float):
    """Generalized advantage estimation over [E, S] sequences (time on axis 1), in JAX.

    discounts[e, s]: the discount between step s and s + 1 (the paper discounts per environment step:
    gamma at a chunk's last decision, 1 between the decisions of one chunk); dones[e, s]: the episode
    ends after step s (no bootstrap; padding after an episode must have done=True, reward=0).
        delta_s = r_s + d_s (1 - done_s) V_{s+1} - V_s,   A_s = delta_s + d_s lam (1 - done_s) A_{s+1}
    Returns (advantages, returns = advantages + values), f32[E, S].
    """
    rewards, values = jnp.asarray(rewards, jnp.float32), jnp.asarray(values, jnp.float32)
    cont = jnp.asarray(discounts, jnp.float32) * (1.0 - jnp.asarray(dones, jnp.float32))
    next_values = jnp.concatenate([values[:, 1:], jnp.zeros_like(values[:, :1])], axis=1)
    deltas = rewards + cont * next_values - values

    def back(carry, x):
        delta, c = x
        adv = delta + c * lam * carry
        return adv, adv

    _, adv = jax.lax.scan(back, jnp.zeros(rewards.shape[0], jnp.float32), (deltas.T, cont.T), reverse=True)
    adv = adv.T
    return adv, adv + values


def make_optimizer(cfg: PPOConfig) -> optax.GradientTransformation:
    return optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(cfg.lr, eps=1e-5))


def _wmean(x, w):
    return jnp.sum(x * w) / jnp.maximum(jnp.sum(w), 1.0)


def ppo_loss(params, batch: Mapping[str, jax.Array], cfg: PPOConfig):
    """batch: one minibatch (keys of the module docstring plus weight f32[M], 0 for padding).
    -> (loss, metrics {pg_loss, value_loss, entropy, approx_kl, clip_frac})."""
    w = batch["weight"]
    logp, ent, value = ctl.evaluate(params, batch["features"], batch["masked"], batch["count"], batch["order"])
    log_ratio = logp - batch["old_log_prob"]
    ratio = jnp.exp(log_ratio)
    adv = batch["advantages"]
    pg = -jnp.minimum(ratio * adv, jnp.clip(ratio, 1.0 - cfg.clip_eps, 1.0 + cfg.clip_eps) * adv)
    v_err = jnp.square(value - batch["returns"])
    if cfg.value_clip > 0:
        v_clipped = batch["old_value"] + jnp.clip(value - batch["old_value"], -cfg.value_clip, cfg.value_clip)
        v_err = jnp.maximum(v_err, jnp.square(v_clipped - batch["returns"]))
    pg_loss, v_loss, ent_mean = _wmean(pg, w), 0.5 * _wmean(v_err, w), _wmean(ent, w)
    loss = pg_loss + cfg.value_coef * v_loss - cfg.entropy_coef * ent_mean
    metrics = {"pg_loss": pg_loss, "value_loss": v_loss, "entropy": ent_mean,
               # k3 estimator of KL(old || new): unbiased, >= 0
               "approx_kl": _wmean(ratio - 1.0 - log_ratio, w),
               "clip_frac": _wmean((jnp.abs(ratio - 1.0) > cfg.clip_eps).astype(jnp.float32), w)}
    return loss, metrics


def make_update_step(cfg: PPOConfig, tx: optax.GradientTransformation) -> Callable:
    """jitted (params, opt_state, minibatch) -> (params, opt_state, metrics)."""

    @jax.jit
    def step(params, opt_state, batch):
        (loss, metrics), grads = jax.value_and_grad(ppo_loss, has_aux=True)(params, batch, cfg)
        updates, opt_state = tx.update(grads, opt_state, params)
        params = optax.apply_updates(params, updates)
        return params, opt_state, {**metrics, "loss": loss, "grad_norm": _global_norm(grads)}

    return step


@jax.jit
def _evaluate_jit(params, feats, masked, count, order):
    return ctl.evaluate(params, feats, masked, count, order)


def evaluate_decisions(params, data: Mapping[str, np.ndarray], chunk: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """(log_prob f32[N], value f32[N]) of recorded decisions under `params`, in fixed-size chunks
    (one compilation per chunk size, whatever N is)."""
    n = int(data["count"].shape[0])
    logps, values = [], []
    for lo in range(0, n, chunk):
        idx = np.arange(lo, lo + chunk) % max(n, 1)
        lp, _, v = _evaluate_jit(params, data["features"][idx], data["masked"][idx], data["count"][idx],
                                 data["order"][idx])
        take = min(chunk, n - lo)
        logps.append(np.asarray(lp)[:take])
        values.append(np.asarray(v)[:take])
    if not logps:
        return np.zeros((0,), np.float32), np.zeros((0,), np.float32)
    return np.concatenate(logps), np.concatenate(values)


MINIBATCH_KEYS = ("features", "masked", "count", "order", "old_log_prob", "advantages", "returns", "old_value")


def ppo_update(params, opt_state, data: Mapping[str, np.ndarray], key, *, cfg: PPOConfig,
               update_step: Callable) -> tuple[Any, Any, dict[str, float]]:
    """`cfg.epochs` passes of shuffled minibatches (padded to `cfg.minibatch_size` with weight 0, so
    every minibatch has one shape). Returns the new params, opt_state and the metrics averaged over
    minibatches (plus `epochs_run`)."""
    n = int(data["count"].shape[0])
    if n == 0:
        raise ValueError("ppo_update got no transitions")
    adv = np.asarray(data["advantages"], np.float32)
    if cfg.normalize_advantages and n > 1:
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    data = {**{k: data[k] for k in MINIBATCH_KEYS}, "advantages": adv}
    mb = cfg.minibatch_size
    n_mb = -(-n // mb)
    rows: list[dict] = []
    epochs_run = 0
    # host-side shuffles seeded from the key: a jax permutation would compile once per rollout size
    seeds = np.asarray(jax.random.randint(key, (cfg.epochs,), 0, np.iinfo(np.int32).max))
    for epoch in range(cfg.epochs):
        perm = np.random.default_rng(int(seeds[epoch])).permutation(n)
        perm = np.concatenate([perm, np.zeros(n_mb * mb - n, perm.dtype)])
        weight = np.concatenate([np.ones(n, np.float32), np.zeros(n_mb * mb - n, np.float32)])
        epoch_rows = []
        for b in range(n_mb):
            idx = perm[b * mb:(b + 1) * mb]
            batch = {k: v[idx] for k, v in data.items()}
            batch["weight"] = weight[b * mb:(b + 1) * mb]
            params, opt_state, m = update_step(params, opt_state, batch)
            epoch_rows.append(m)
        epoch_rows = jax.device_get(epoch_rows)
        rows += epoch_rows
        epochs_run += 1
        if cfg.target_kl > 0 and np.mean([r["approx_kl"] for r in epoch_rows]) > cfg.target_kl:
            break
    out = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
    out["epochs_run"] = epochs_run
    return params, opt_state, out


def explained_variance(values: np.ndarray, returns: np.ndarray) -> float:
    var = float(np.var(returns))
    return float("nan") if var == 0 else 1.0 - float(np.var(returns - values)) / var
