"""Commitment rules of reverse masked diffusion (paper §3.4-3.5, SPEC §7), as pure jnp functions.

Every rule sees one target span of a batch: `masked: bool[B, T]` (still [MASK]) and `conf: f32[B, T]`
(confidence of the token sampled at each position this step) and returns `commit: bool[B, T]`, a
subset of `masked`. Blocks run left to right over the span (time-major for actions): the current
block of a row is the first block that still holds a masked position; only it is decoded.

- `threshold_commit` (Fast-dLLM / dInfer): every candidate with conf >= tau, and always the most
  confident one, so each step makes progress.
- `count_commit` (LLaDA low-confidence remasking): the `count` most confident candidates.
- `cosine_remaining` (MaskGIT): how many positions stay masked after each step of an S-step schedule.

Ties go to the lower position (stable sorts), identically in the numpy reference of the tests.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np


def block_ids(length: int, block_len: int) -> np.ndarray:
    """int32[T]: block index of each position; block_len <= 0 means one block over the whole span."""
    if block_len <= 0 or block_len >= length:
        return np.zeros(length, np.int32)
    return (np.arange(length) // block_len).astype(np.int32)


def current_block_candidates(masked, block_len: int):
    """bool[B, T]: masked positions inside each row's current (first unfinished) block."""
    t = masked.shape[-1]
    blocks_np = block_ids(t, block_len)
    n_blocks = int(blocks_np[-1]) + 1 if t else 0
    blocks = jnp.asarray(blocks_np)
    first = jnp.min(jnp.where(masked, blocks, n_blocks), axis=-1, keepdims=True)
    return masked & (blocks == first)


def _best(conf, candidates):
    scored = jnp.where(candidates, conf, -jnp.inf)
    best = jnp.argmax(scored, axis=-1)
    one_hot = jnp.arange(conf.shape[-1]) == best[..., None]
    return one_hot & candidates


def threshold_commit(conf, masked, *, tau: float, block_len: int):
    """Commit every current-block candidate with conf >= tau, plus the best candidate of each row."""
    cand = current_block_candidates(masked, block_len)
    return cand & ((conf >= tau) | _best(conf, cand))


def _rank(conf, candidates):
    """int32[B, T]: 0 for the most confident candidate, 1 for the next ...; non-candidates rank last."""
    scored = jnp.where(candidates, conf, -jnp.inf)
    order = jnp.argsort(-scored, axis=-1, stable=True)
    return jnp.argsort(order, axis=-1, stable=True)


def count_commit(conf, masked, count, *, block_len: int = 0):
    """Commit the `count` (int scalar or int[B]) most confident current-block candidates."""
    cand = current_block_candidates(masked, block_len)
    count = jnp.asarray(count)
    if count.ndim == 1:
        count = count[:, None]
    return cand & (_rank(conf, cand) < count)


def cosine_remaining(length: int, steps: int) -> np.ndarray:
    """int32[steps]: positions left masked after step k = floor(T cos(pi/2 (k+1)/S)); the last is 0."""
    if steps < 1:
        raise ValueError(f"cosine schedule steps={steps} must be >= 1")
    rem = [int(math.floor(length * math.cos(math.pi / 2 * (k + 1) / steps))) for k in range(steps)]
    rem[-1] = 0
    return np.asarray(rem, np.int32)


def cosine_commit(conf, masked, step, remaining_table):
    """MaskGIT step: commit the most confident masked positions so that `remaining_table[step]`
    stay masked (at least one commit while any is masked; the last step commits all)."""
    table = jnp.asarray(remaining_table)
    keep = table[jnp.minimum(step, table.shape[0] - 1)]
    n_masked = jnp.sum(masked, axis=-1)
    count = jnp.maximum(n_masked - keep, jnp.minimum(n_masked, 1))
    return count_commit(conf, masked, count, block_len=0)


def worst_case_steps(kind: str, length: int, *, block_len: int = 0, tokens_per_step: int = 1,
                     steps: int = 1) -> int:
    """Most evaluations a span can take under a schedule (the decode loop's step cap)."""
    if kind in ("threshold", "controller"):  # each step commits at least one position
        return length
    if kind == "base":
        blocks = block_ids(length, block_len)
        sizes = np.bincount(blocks)
        return int(sum(math.ceil(int(n) / tokens_per_step) for n in sizes))
    if kind == "cosine":
        return steps
    raise ValueError(f"unknown schedule kind {kind!r}; expected 'base', 'threshold', 'cosine' or 'controller'")
