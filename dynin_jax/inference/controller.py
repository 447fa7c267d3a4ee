"""The learned count-and-position remasking controller of paper §4.3.3 (SPEC §8).

At every denoising step of an action chunk the frozen backbone proposes tokens for all masked action
positions M. Per masked position i the controller sees

    f_i = [h_i ; max_v p_i(v) ; H(p_i) ; p_i^(1) - p_i^(2) ; k/K]            (eq. online_rl_features)

(h_i: the backbone's final hidden state, under stop_gradient; p_i: the restricted action distribution;
k/K = (K - step) / K with K = L_A, so 1 at the fully masked chunk). A position head scores every
masked position (z_i, a remasking score); a count head picks c in {0, ..., |M| - 1}, the number of
positions to remask (reconsider); the c positions are an ordered draw without replacement from M by
Plackett-Luce over z. Everything else in M is committed, so each step commits |M| - c >= 1 tokens and
c = 0 commits all and ends the chunk (eq. online_rl_transition). The log-likelihood factorizes
(eq. online_rl_policy):

    log pi(c, r) = log pi_cnt(c) + sum_{j < c} [ z_{r_j} - logsumexp_{i in M \\ {r_0..r_{j-1}}} z_i ]

Sampling uses an explicit key: c ~ Categorical(count logits restricted to c < |M|); the order is the
Gumbel-top-k ordering of z (an exact Plackett-Luce draw). Greedy (inference): the most likely c and
the c largest scores. A value head on the pooled features serves PPO (`dynin_jax.rl.ppo`).

Params are a plain dict of arrays (Orbax saves it as is):
  embed {w [F, W], b [W]}      per-position trunk, F = hidden_dim + 4
  pos   {w1 [W, W], b1, w2 [W], b2 [], lin [4]}   score = MLP(e_i) + lin . scalars_i
  count {w1 [W + 2, W], b1, w2 [W, L_A], b2 [L_A]} on [masked mean of e ; |M|/L_A ; k/K]
  value {w1 [W + 2, W], b1, w2 [W], b2 []}
`pos.lin` starts at (-conf_prior, 0, 0, 0): before training the least confident positions are the
likeliest to be remasked, the ordering of the confidence-based schedules.

    ctrl = Controller(ControllerConfig(hidden_dim=128, action_len=35), init_params(cfg, key))
    policy = Policy.load(ckpt, controller=ctrl)             # or controller=load_controller("runs/rl/checkpoints")

It is trained by PPO in `dynin_jax.rl` (which imports it); inference needs only this module.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from dynin_jax.io.checkpoint import Checkpointer, CheckpointError, resolve_weights_path

NEG = -1e9          # finite "minus infinity": keeps where-masked gradients free of NaN
NUM_SCALARS = 4     # max p, entropy, p1 - p2, k/K
TRACE_DTYPES = ("float32", "bfloat16", "float16")
CHECKPOINT_KIND = "rl_controller"


@dataclasses.dataclass(frozen=True)
class ControllerConfig:
    """hidden_dim: D of the frozen backbone; action_len: L_A (= K, the step cap); width: hidden units;
    conf_prior: initial weight of -max p in the scores; trace_dtype: dtype of features recorded for PPO."""

    hidden_dim: int
    action_len: int
    width: int = 64
    conf_prior: float = 4.0
    trace_dtype: str = "float32"

    def __post_init__(self):
        for name in ("hidden_dim", "action_len", "width"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"ControllerConfig.{name}={getattr(self, name)} must be >= 1")
        if self.trace_dtype not in TRACE_DTYPES:
            raise ValueError(f"ControllerConfig.trace_dtype={self.trace_dtype!r} must be one of {TRACE_DTYPES}")

    @property
    def feature_dim(self) -> int:
        return self.hidden_dim + NUM_SCALARS

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "ControllerConfig":
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - fields)
        if unknown:
            raise ValueError(f"unknown controller config keys {unknown}; expected {sorted(fields)}")
        return cls(**dict(d))


def _dense_init(key, fan_in: int, fan_out: int, scale: float = 1.0):
    return scale * jax.random.normal(key, (fan_in, fan_out), jnp.float32) / np.sqrt(fan_in)


def init_params(cfg: ControllerConfig, key) -> dict:
    """Fresh controller parameters (dict of float32 arrays; layout in the module docstring)."""
    k = jax.random.split(key, 7)
    w, f, l_a = cfg.width, cfg.feature_dim, cfg.action_len
    zeros = lambda *s: jnp.zeros(s, jnp.float32)  # noqa: E731
    return {
        "embed": {"w": _dense_init(k[0], f, w), "b": zeros(w)},
        "pos": {"w1": _dense_init(k[1], w, w), "b1": zeros(w), "w2": _dense_init(k[2], w, 1, 0.1)[:, 0],
                "b2": zeros(), "lin": jnp.asarray([-cfg.conf_prior, 0.0, 0.0, 0.0], jnp.float32)},
        "count": {"w1": _dense_init(k[3], w + 2, w), "b1": zeros(w), "w2": _dense_init(k[4], w, l_a, 0.01),
                  "b2": zeros(l_a)},
        "value": {"w1": _dense_init(k[5], w + 2, w), "b1": zeros(w), "w2": _dense_init(k[6], w, 1, 0.1)[:, 0],
                  "b2": zeros()},
    }


# ---- features and heads ---------------------------------------------------------------------------
def features(hidden, probs, step, num_steps: int):
    """hidden f32[B, T, D], probs f32[B, T, V], step int32[] (0-based evaluation index) ->
    f32[B, T, D + 4] = [h ; max p ; entropy ; p1 - p2 ; k/K], all under stop_gradient (the backbone
    is frozen: no gradient reaches it through the controller)."""
    hidden = jax.lax.stop_gradient(hidden).astype(jnp.float32)
    probs = jax.lax.stop_gradient(probs).astype(jnp.float32)
    top2 = jax.lax.top_k(probs, 2)[0] if probs.shape[-1] > 1 else jnp.concatenate(
        [probs, jnp.zeros_like(probs)], axis=-1)
    entropy = jnp.sum(jax.scipy.special.entr(probs), axis=-1)
    k_over_k = (num_steps - jnp.asarray(step, jnp.float32)) / num_steps
    k_feat = jnp.broadcast_to(k_over_k, probs.shape[:-1])
    scalars = jnp.stack([top2[..., 0], entropy, top2[..., 0] - top2[..., 1], k_feat], axis=-1)
    return jax.lax.stop_gradient(jnp.concatenate([hidden, scalars], axis=-1))


def heads(params, feats, masked):
    """feats f32[B, T, F], masked bool[B, T] -> (scores f32[B, T] (NEG off M), count_logits f32[B, L_A]
    (NEG for c >= |M|; only c = 0 when M is empty), value f32[B])."""
    feats = feats.astype(jnp.float32)
    e = jax.nn.relu(feats @ params["embed"]["w"] + params["embed"]["b"])                  # [B, T, W]
    p = params["pos"]
    scores = jax.nn.relu(e @ p["w1"] + p["b1"]) @ p["w2"] + p["b2"] + feats[..., -NUM_SCALARS:] @ p["lin"]
    scores = jnp.where(masked, scores, NEG)
    m = masked.astype(jnp.float32)
    n_m = jnp.sum(m, axis=-1)
    pooled = jnp.sum(e * m[..., None], axis=1) / jnp.maximum(n_m, 1.0)[:, None]
    l_a = params["count"]["b2"].shape[-1]
    g = jnp.concatenate([pooled, (n_m / l_a)[:, None], feats[:, 0, -1:]], axis=-1)         # [B, W + 2]

    def mlp(h):
        return jax.nn.relu(g @ h["w1"] + h["b1"]) @ h["w2"] + h["b2"]

    valid_c = jnp.arange(l_a)[None] < jnp.maximum(n_m, 1.0)[:, None]
    count_logits = jnp.where(valid_c, mlp(params["count"]), NEG)
    return scores, count_logits, mlp(params["value"])


def remask_ranks(order):
    """int32[B, T] permutation -> rank of each position in it (0 = first drawn)."""
    return jnp.argsort(order, axis=-1, stable=True).astype(jnp.int32)


def sample(scores, count_logits, masked, key, *, greedy: bool):
    """-> (count int32[B], order int32[B, T]): c and the draw order (masked positions first, in draw
    order; only the first c are remasked). greedy: argmax c and descending scores."""
    if greedy:
        count = jnp.argmax(count_logits, axis=-1)
        keyed = scores
    else:
        k_count, k_pos = jax.random.split(key)
        count = jax.random.categorical(k_count, count_logits, axis=-1)
        keyed = scores + jnp.where(masked, jax.random.gumbel(k_pos, scores.shape, jnp.float32), 0.0)
    keyed = jnp.where(masked, keyed, 2 * NEG)  # off-M positions strictly last
    order = jnp.argsort(-keyed, axis=-1, stable=True)
    return count.astype(jnp.int32), order.astype(jnp.int32)


def commit_mask(count, order, masked):
    """bool[B, T]: masked positions that are not among the first `count` of `order`."""
    remask = remask_ranks(order) < count[:, None]
    return masked & ~remask


def count_log_prob(count_logits, count):
    return jnp.take_along_axis(jax.nn.log_softmax(count_logits, axis=-1), count[:, None], axis=-1)[:, 0]


def position_log_prob(scores, count, order):
    """Plackett-Luce log-probability of the first `count` entries of `order` (scores NEG off M)."""
    z = jnp.take_along_axis(scores, order, axis=-1)
    lse_rest = jax.lax.cumlogsumexp(z, axis=z.ndim - 1, reverse=True)   # logsumexp over the not-yet-drawn
    terms = z - lse_rest
    first_c = jnp.arange(z.shape[-1])[None] < count[:, None]
    return jnp.sum(jnp.where(first_c, terms, 0.0), axis=-1)


def log_prob(scores, count_logits, count, order):
    """f32[B]: log pi_cnt(c) + log pi_pos(r | c, z) (eq. online_rl_policy)."""
    return count_log_prob(count_logits, count) + position_log_prob(scores, count, order)


def entropy(scores, count_logits, masked):
    """f32[B]: exact count entropy + P(c >= 1) x entropy of the first Plackett-Luce draw (a cheap
    stand-in for the entropy of the ordered draw, used as PPO's exploration bonus)."""
    pc = jax.nn.softmax(count_logits, axis=-1)
    h_count = -jnp.sum(pc * jax.nn.log_softmax(count_logits, axis=-1), axis=-1)
    pz = jax.nn.softmax(scores, axis=-1)
    h_first = -jnp.sum(jnp.where(masked, pz * jax.nn.log_softmax(scores, axis=-1), 0.0), axis=-1)
    return h_count + (1.0 - pc[:, 0]) * h_first


def evaluate(params, feats, masked, count, order):
    """Re-score recorded decisions: -> (log_prob f32[B], entropy f32[B], value f32[B])."""
    scores, count_logits, value = heads(params, feats, masked)
    return log_prob(scores, count_logits, count, order), entropy(scores, count_logits, masked), value


# ---- the decode schedule --------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class ControllerSchedule:
    """`inference.decode.ActionController` of this controller. greedy: inference decisions (else
    sampled from the decode key); trace: record features and decisions per step for PPO."""

    config: ControllerConfig
    greedy: bool = True
    trace: bool = False

    def __call__(self, cparams, hidden, probs, masked, step, key):
        cfg = self.config
        if hidden.shape[-1] != cfg.hidden_dim or hidden.shape[-2] != cfg.action_len:
            raise ValueError(f"controller expects action hidden states [B, {cfg.action_len}, {cfg.hidden_dim}] "
                             f"(ControllerConfig action_len, hidden_dim), the backbone gives "
                             f"{list(hidden.shape)}")
        feats = features(hidden, probs, step, cfg.action_len)
        scores, count_logits, _ = heads(cparams, feats, masked)
        count, order = sample(scores, count_logits, masked, key, greedy=self.greedy)
        commit = commit_mask(count, order, masked)
        record = {}
        if self.trace:
            record = {"features": feats.astype(jnp.dtype(cfg.trace_dtype)), "masked": masked,
                      "count": count, "order": order, "valid": jnp.any(masked, axis=-1)}
        return commit, record


@dataclasses.dataclass(frozen=True)
class Controller:
    """A controller config with its parameters, as `Policy(controller=...)` takes it."""

    config: ControllerConfig
    params: Any
    greedy: bool = True
    trace: bool = False
    meta: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    @property
    def schedule(self) -> ControllerSchedule:
        return ControllerSchedule(self.config, greedy=self.greedy, trace=self.trace)

    def replace(self, **kw) -> "Controller":
        return dataclasses.replace(self, **kw)


# ---- checkpoints ----------------------------------------------------------------------------------
def controller_meta(cfg: ControllerConfig, step: int, **extra) -> dict[str, Any]:
    return {"kind": CHECKPOINT_KIND, "controller_config": cfg.to_dict(), "step": int(step), **extra}


def abstract_params(cfg: ControllerConfig):
    return jax.eval_shape(lambda: init_params(cfg, jax.random.key(0)))


def load_controller(path: str, *, greedy: bool = True) -> Controller:
    """Restore a controller checkpoint: a `checkpoints` directory (latest step) or one step directory
    written by `dynin_jax.rl.train` (Orbax items params / opt_state / meta)."""
    directory, step = resolve_weights_path(os.fspath(path))
    ckpt = Checkpointer(directory, keep=10**6)
    try:
        meta = ckpt.read_meta(step)
        if meta.get("kind") != CHECKPOINT_KIND or "controller_config" not in meta:
            raise CheckpointError(f"{directory}/{step} is not a remasking-controller checkpoint (meta kind "
                                  f"{meta.get('kind')!r}; expected {CHECKPOINT_KIND!r}); train one with "
                                  f"`python train.py --config configs/rl_remask.py`")
        cfg = ControllerConfig.from_dict(meta["controller_config"])
        device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
        abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=device),
                                abstract_params(cfg))
        params, _, _ = ckpt.restore(step, abstract)
    finally:
        ckpt.close()
    return Controller(cfg, params, greedy=greedy, meta=meta)
