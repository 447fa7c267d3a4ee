"""World-model candidate reranking (paper §3.4, eqs. wm_energy, base_policy_distribution, rerank_score,
rerank_gate).

Starting from the Policy output c0 (relative action bins) with its per-position commit confidence and
frozen base-Policy distributions pi_i (the restricted distribution at the step that committed
position i), the candidate set C replaces low-confidence tokens by high-probability alternatives:

    positions   the `num_positions` lowest-confidence action positions of c0
    singles     c0 with one of those positions set to its r-th best alternative (r < top_k)
    combined    c0 with all of them set to their r-th best alternative (if `combined`)

Every candidate is scored against one fixed reference visual span y (the predicted goal, or the
next state predicted once from c0), in one batched World Modeling forward:

    E_WM(c) = -1/|Y| sum_j log p(y_j | x_t, instruction, c, o_WM)       (next-state span all [MASK])
    E_PO(c) = -1/L_A sum_i log pi_i(c_i)
    J(c)    = E_WM(c) + alpha_prior E_PO(c)
    c*      = argmin_{c in C} J(c);  accepted iff E_WM(c0) - E_WM(c*) >= delta  and  J(c0) - J(c*) > 0
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dynin_jax.inference.backbone import Backbone
from dynin_jax.inference.layouts import DecodeLayout

_LOG_FLOOR = 1e-30


@dataclasses.dataclass(frozen=True)
class RerankSettings:
    """num_positions: low-confidence positions replaced; top_k: alternatives per position;
    combined: also the candidates that replace all those positions at once; alpha_prior >= 0: Policy
    prior weight; delta: required world-model energy margin (nats). The paper gives no values for
    alpha_prior and delta; these defaults are ours."""

    num_positions: int = 4
    top_k: int = 2
    combined: bool = True
    alpha_prior: float = 0.5
    delta: float = 0.01

    def __post_init__(self):
        if self.num_positions < 1 or self.top_k < 1:
            raise ValueError(f"RerankSettings.num_positions={self.num_positions} and top_k={self.top_k} "
                             "must be >= 1")
        if self.alpha_prior < 0:
            raise ValueError(f"RerankSettings.alpha_prior={self.alpha_prior} must be >= 0")

    def num_candidates(self) -> int:
        return self.num_positions * self.top_k + (self.top_k if self.combined else 0)


class RerankResult(NamedTuple):
    """actions int32[B, T] relative bins (c* where accepted, else c0); accepted bool[B];
    candidates int32[B, C, T]; e_wm, e_po, j: f32[B, 1 + C] (index 0 is c0); best int32[B]
    (index of c* in the candidate axis, 0-based over C)."""

    actions: jax.Array
    accepted: jax.Array
    candidates: jax.Array
    e_wm: jax.Array
    e_po: jax.Array
    j: jax.Array
    best: jax.Array


def candidate_actions(c0, confidence, base_probs, settings: RerankSettings):
    """c0: int[B, T] relative bins; confidence: f32[B, T]; base_probs: f32[B, T, V] -> int32[B, C, T]."""
    b, t = c0.shape
    m = min(settings.num_positions, t)
    k = min(settings.top_k, base_probs.shape[-1] - 1)
    if k < 1:
        raise ValueError("reranking needs at least 2 action bins")
    pos = jnp.argsort(confidence, axis=-1, stable=True)[:, :m]                       # [B, m] lowest first
    probs_at = jnp.take_along_axis(base_probs, pos[..., None], axis=1)               # [B, m, V]
    cur = jnp.take_along_axis(c0, pos, axis=1)                                        # [B, m]
    probs_at = jnp.where(jax.nn.one_hot(cur, probs_at.shape[-1], dtype=bool), -jnp.inf, probs_at)
    _, alt = jax.lax.top_k(probs_at, k)                                               # [B, m, k]
    onehot_pos = jax.nn.one_hot(pos, t, dtype=bool)                                   # [B, m, T]
    singles = jnp.where(onehot_pos[:, :, None, :], alt[..., None], c0[:, None, None, :])  # [B, m, k, T]
    cands = [singles.reshape(b, m * k, t)]
    if settings.combined:
        any_pos = jnp.any(onehot_pos, axis=1)                                          # [B, T]
        # value at each selected position for alternative rank r: scatter alt[:, j, r] to pos[:, j]
        scat = jnp.einsum("bmt,bmk->bkt", onehot_pos.astype(jnp.int32), alt.astype(jnp.int32))
        cands.append(jnp.where(any_pos[:, None, :], scat, c0[:, None, :]))
    return jnp.concatenate(cands, axis=1).astype(jnp.int32)


def policy_prior_energy(candidates, base_probs):
    """E_PO: candidates int[B, C, T], base_probs f32[B, T, V] -> f32[B, C]."""
    p = jnp.take_along_axis(base_probs[:, None], candidates[..., None], axis=-1)[..., 0]
    return -jnp.mean(jnp.log(jnp.maximum(p, _LOG_FLOOR)), axis=-1)


def wm_energy(backbone: Backbone, params, wm_layout: DecodeLayout, wm_tokens, action_candidates, reference,
              vocab: tuple[int, int]):
    """E_WM of each candidate against one reference.

    wm_tokens: int32[B, L] World Modeling query (context filled); action_candidates: int32[B, C, T_a]
    global action ids; reference: int32[B, T_y] global vision ids -> f32[B, C]. The next-state span is
    set to [MASK] and all B*C rows go through the backbone as one batch.
    """
    act = wm_layout.span("action")
    tgt = wm_layout.targets[0]
    b, c, _ = action_candidates.shape
    rows = jnp.broadcast_to(wm_tokens[:, None], (b, c, wm_layout.length))
    rows = rows.at[:, :, act.slice].set(action_candidates)
    rows = rows.reshape(b * c, wm_layout.length)
    hidden = backbone.hidden_at(params, rows, np.arange(tgt.start, tgt.stop))
    logp = jax.nn.log_softmax(backbone.head(params, hidden, *vocab).astype(jnp.float32), axis=-1)
    y = jnp.repeat(reference - vocab[0], c, axis=0)
    nll = -jnp.take_along_axis(logp, y[..., None], axis=-1)[..., 0]
    return jnp.mean(nll, axis=-1).reshape(b, c)


def rerank_gate(e_wm0, j0, e_wm_star, j_star, delta: float):
    """eq. rerank_gate: both the world-model margin and a strict ranking-score improvement."""
    return (e_wm0 - e_wm_star >= delta) & (j0 - j_star > 0)


def select(c0, candidates, e_wm, e_po, settings: RerankSettings, *, alpha_prior=None, delta=None) -> RerankResult:
    """Given energies over [c0, candidates...] (f32[B, 1 + C]), pick c* and apply the gate.
    alpha_prior / delta (possibly traced) override the settings' values."""
    alpha = settings.alpha_prior if alpha_prior is None else alpha_prior
    delta = settings.delta if delta is None else delta
    j = e_wm + alpha * e_po
    best = jnp.argmin(j[:, 1:], axis=-1)
    take = lambda x: jnp.take_along_axis(x[:, 1:], best[:, None], axis=1)[:, 0]  # noqa: E731
    accepted = rerank_gate(e_wm[:, 0], j[:, 0], take(e_wm), take(j), delta)
    c_star = jnp.take_along_axis(candidates, best[:, None, None], axis=1)[:, 0]
    actions = jnp.where(accepted[:, None], c_star, c0)
    return RerankResult(actions.astype(jnp.int32), accepted, candidates, e_wm, e_po, j, best.astype(jnp.int32))


def make_reranker(backbone: Backbone, wm_layout: DecodeLayout, action_start: int, vision_vocab: tuple[int, int],
                  settings: RerankSettings):
    """Jitted (params, c0 int[B,T] relative, confidence, base_probs, wm_tokens int[B,L], reference
    int[B,T_y] global, alpha_prior, delta) -> RerankResult. The candidate-set sizes of `settings` are
    compiled in; alpha_prior and delta are arguments (default: the settings' values)."""

    def rerank(params, c0, confidence, base_probs, wm_tokens, reference, alpha_prior, delta):
        cands = candidate_actions(c0, confidence, base_probs, settings)
        everyone = jnp.concatenate([c0[:, None], cands], axis=1)                   # [B, 1 + C, T]
        e_wm = wm_energy(backbone, params, wm_layout, wm_tokens, everyone + action_start, reference, vision_vocab)
        e_po = policy_prior_energy(everyone, base_probs)
        return select(c0, cands, e_wm, e_po, settings, alpha_prior=alpha_prior, delta=delta)

    jitted = jax.jit(rerank)

    def call(params, c0, confidence, base_probs, wm_tokens, reference, alpha_prior=None, delta=None):
        a = settings.alpha_prior if alpha_prior is None else alpha_prior
        d = settings.delta if delta is None else delta
        return jitted(params, c0, confidence, base_probs, wm_tokens, reference, jnp.float32(a), jnp.float32(d))

    return call
