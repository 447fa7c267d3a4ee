"""Offline decoding fidelity (paper Table dinfer_acceleration): token accuracy and normalized action MAE
of decoded chunks against held-out targets, and agreement between two decoders (e.g. cache vs no-cache).

Actions are compared in normalized space through bin centres, `2 (b + 1/2) / B_A - 1`, as the
paper's action MAE.
"""

from __future__ import annotations

import numpy as np

from dynin_jax.tokenizers.action import bins_to_normalized


def action_fidelity(decoded, reference, *, action_start: int, num_bins: int) -> dict[str, float]:
    """decoded, reference: int[N, T] global action ids -> {token_acc, action_mae} (normalized units)."""
    d = np.asarray(decoded, np.int64) - action_start
    r = np.asarray(reference, np.int64) - action_start
    if d.shape != r.shape:
        raise ValueError(f"decoded {d.shape} and reference {r.shape} action tokens differ in shape")
    for name, x in (("decoded", d), ("reference", r)):
        if x.size and (x.min() < 0 or x.max() >= num_bins):
            raise ValueError(f"{name} action ids outside the {num_bins} active bins")
    mae = np.abs(bins_to_normalized(d, num_bins) - bins_to_normalized(r, num_bins))
    return {"token_acc": float(np.mean(d == r)), "action_mae": float(np.mean(mae))}
