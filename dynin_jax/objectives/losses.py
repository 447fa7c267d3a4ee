"""Masked-diffusion losses (paper eqs. mdm_loss, stage1_loss; SPEC §4).

The unified head is sliced to the target modality's vocabulary before the cross-entropy
(`target_vocab_range`, `select_target`), so labels are ids relative to the slice start.

Rows whose loss mask is empty (batch padding) are left out of the batch mean; `corrupt` masks at
least one target token per example, so for real rows this is the paper's 1/N_o.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from dynin_jax.objectives.layouts import LayoutSpec, Objective
from dynin_jax.tokens import Modality, TokenSpace


def target_vocab_range(layout: LayoutSpec, space: TokenSpace, num_bins: int) -> tuple[int, int]:
    """[start, stop) of the head slice for the layout's target: the active B_A action bins, the
    vision block, the text block, or the target's sensor block."""
    modality = layout.target.modality
    if modality == Modality.ACTION:
        return space.action_range(num_bins)
    return space.range(modality)


def select_target(logits: Float[Array, "b l v"], tokens: Int[Array, "b l"], loss_mask: Bool[Array, "b l"],
                  layout: LayoutSpec, vocab_range: tuple[int, int]):
    """Cut full-sequence logits / clean tokens / loss mask to the target span and vocab slice.

    Returns (logits: [B, T, stop - start], labels: int32[B, T] relative to start, loss_mask: bool[B, T]).
    """
    start, stop = vocab_range
    sl = layout.target_slice
    return logits[:, sl, start:stop], (tokens[:, sl] - start).astype(jnp.int32), loss_mask[:, sl]


def _row_mean(per_row: Float[Array, " b"], has_mask: Bool[Array, " b"]) -> Float[Array, ""]:
    rows = jnp.maximum(jnp.sum(has_mask), 1)
    return jnp.sum(jnp.where(has_mask, per_row, 0.0)) / rows


def mdm_loss(logits: Float[Array, "b t v"], labels: Int[Array, "b t"], loss_mask: Bool[Array, "b t"],
             rho: Float[Array, " b"]) -> Float[Array, ""]:
    """mean_b 1/(rho_b T) sum_{i masked} -log softmax(logits_bi)[labels_bi]  (T = full target length)."""
    logp = jax.nn.log_softmax(logits.astype(jnp.float32), axis=-1)
    label_logp = jnp.take_along_axis(logp, labels[..., None].astype(jnp.int32), axis=-1)[..., 0]
    nll = jnp.sum(jnp.where(loss_mask, -label_logp, 0.0), axis=1)
    per_row = nll / (rho.astype(jnp.float32) * labels.shape[1])
    return _row_mean(per_row, jnp.any(loss_mask, axis=1))


def bin_centers(num_bins: int) -> Float[Array, " r"]:
    """gamma_r = 2 (r + 1/2) / B_A - 1: float32[B_A]."""
    return 2.0 * (jnp.arange(num_bins, dtype=jnp.float32) + 0.5) / num_bins - 1.0


def expected_bin_mae(action_logits: Float[Array, "b t r"], target_norm: Float[Array, "b t"],
                     loss_mask: Bool[Array, "b t"]) -> Float[Array, ""]:
    """mean_b 1/|M_b| sum_{i in M_b} |sum_r softmax_r(logits_bi) gamma_r - target_bi|.

    action_logits are sliced to the B_A active bins; target_norm is the normalized action in [-1, 1].
    """
    probs = jax.nn.softmax(action_logits.astype(jnp.float32), axis=-1)
    expected = probs @ bin_centers(action_logits.shape[-1])
    err = jnp.where(loss_mask, jnp.abs(expected - target_norm.astype(jnp.float32)), 0.0)
    count = jnp.sum(loss_mask, axis=1)
    per_row = jnp.sum(err, axis=1) / jnp.maximum(count, 1)
    return _row_mean(per_row, count > 0)


def mixture_loss(request_losses: Sequence[tuple["Objective | str", Array, Array | None]],
                 lambdas: Mapping["Objective | str", float], beta: float) -> Float[Array, ""]:
    """1/|A_n| sum_{o in A_n} lambda_o [L_MDM(o) + 1[o = PO] beta L_bin]  (paper eq. stage1_loss).

    request_losses: one (objective, mdm, bin_mae) per scheduled request of the micro-step; bin_mae is
    None where there is no auxiliary (Stage 2, non-PO requests).
    """
    if not request_losses:
        raise ValueError("mixture_loss: request_losses is empty (the multiset A_n needs >= 1 request)")
    lam = {Objective.parse(k): float(v) for k, v in lambdas.items()}
    total = 0.0
    for i, (objective, mdm, bin_mae) in enumerate(request_losses):
        o = Objective.parse(objective)
        if o not in lam:
            raise ValueError(f"mixture_loss: no lambda for objective {o} (lambdas has "
                             f"{', '.join(str(k) for k in lam) or 'nothing'})")
        term = mdm
        if bin_mae is not None:
            if o is not Objective.PO:
                raise ValueError(f"mixture_loss: request {i} ({o}) has a bin-MAE term; it applies to PO only")
            term = term + beta * bin_mae
        total = total + lam[o] * term
    return total / len(request_losses)
