"""Token-row surgery (SPEC §2): grow an embedding or head from a source vocabulary to the token space.

Importing plain LLaDA (126464 rows) or Dynin-Omni (138752 rows) weights appends the missing rows up
to `TokenSpace.total` (139520): each new row is the mean of the source rows plus small deterministic
Gaussian noise, scaled per dimension by the source rows' standard deviation. The noise keeps the new
tokens distinguishable from each other; the mean keeps them where the model already is.
"""

from __future__ import annotations

import numpy as np

from dynin_jax.tokens import TokenSpace

NOISE_SCALE = 0.01  # in units of the per-dimension std of the source rows
_BLOCK_ROWS = 8192  # rows per step of the mean/std pass (bounds its temporaries)


def accepted_source_vocabs(space: TokenSpace) -> dict[int, str]:
    """Row counts a source checkpoint may have: a prefix of the space ending at a block boundary."""
    return {space.text_size: "text only (plain LLaDA)", space.speech_start: "text + vision (MMaDA)",
            space.action_start: "text + vision + speech (Dynin-Omni)", space.total: "the full token space"}


def row_mean_std(rows_vd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-dimension mean and std over rows, accumulated in float64 block by block (any array or
    strided view, e.g. the transpose of a head kernel).

    rows_vd: [V, D] any float dtype -> (mean fp64[D], std fp64[D]).
    """
    v, d = rows_vd.shape
    s, s2 = np.zeros(d, np.float64), np.zeros(d, np.float64)
    for lo in range(0, v, _BLOCK_ROWS):
        block = np.asarray(rows_vd[lo:lo + _BLOCK_ROWS], np.float64)
        s += block.sum(0)
        s2 += np.square(block).sum(0)
    mean = s / v
    return mean, np.sqrt(np.maximum(s2 / v - np.square(mean), 0.0))


def fill_new_rows(rows_vd: np.ndarray, start: int, *, seed: int, stream: int,
                  noise_scale: float = NOISE_SCALE) -> None:
    """In place: rows [start:] = mean + noise_scale * std * z of rows [:start], z ~ N(0, 1) drawn
    from (seed, stream) row block by row block (the same values as one draw of all new rows)."""
    v, d = rows_vd.shape
    if not 0 < start <= v:
        raise ValueError(f"fill_new_rows: start={start} must be in (0, {v}]")
    mean, std = row_mean_std(rows_vd[:start])
    rng = np.random.default_rng([seed, stream])
    for lo in range(start, v, _BLOCK_ROWS):
        hi = min(lo + _BLOCK_ROWS, v)
        rows_vd[lo:hi] = mean + noise_scale * std * rng.standard_normal((hi - lo, d))


def append_token_rows(rows_vd: np.ndarray, total: int, *, seed: int = 0, stream: int = 0,
                      noise_scale: float = NOISE_SCALE) -> np.ndarray:
    """rows [V_src, D] -> [total, D]: the source rows unchanged, then `total - V_src` new rows.

    Use a distinct `stream` per tensor (wte 0, head 1) so the two get independent noise.
    """
    v = rows_vd.shape[0]
    if v > total:
        raise ValueError(f"append_token_rows: source has {v} rows, more than the target {total}")
    if v == total:
        return rows_vd
    out = np.empty((total, rows_vd.shape[1]), rows_vd.dtype)
    out[:v] = rows_vd
    fill_new_rows(out, v, seed=seed, stream=stream, noise_scale=noise_scale)
    return out
