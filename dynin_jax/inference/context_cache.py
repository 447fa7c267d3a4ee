"""Context reuse of a decoder (`DecodeSettings.cache='prefix'`): which rows a cached step recomputes and
how the context cache is built, used and refreshed.

The first evaluation is a full forward that also returns the K/V of every row; the rows outside the
active set (the targets and the optional `refresh_window` around them) are the context. Each later
step recomputes only the active rows: they write their K/V into their own rows of the cache and attend
over the whole cache (`Backbone.forward_into_cache`). The model is bidirectional, so this is
approximate: the context rows were computed with the targets as they were at the full forward.
`refresh_blocks` rebuilds the cache by a full forward whenever a row moves to a new action block.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from dynin_jax import model as model_lib
from dynin_jax.inference import schedules
from dynin_jax.inference.backbone import Backbone
from dynin_jax.inference.decode_settings import DecodeSettings
from dynin_jax.inference.layouts import DecodeLayout
from dynin_jax.tokens import Modality


def mask_to_context(kv: model_lib.KVCache, context_rows: np.ndarray) -> model_lib.KVCache:
    """The full forward's K/V with every row that is not context masked out as a key.

    Every computed row stays in the cache (the cached steps write their own rows in place); gathering
    the context rows instead would copy the whole K/V once per query."""
    rows = np.zeros(kv.length, bool)
    rows[context_rows] = True
    valid = jnp.broadcast_to(jnp.asarray(rows), (kv.k.shape[1], rows.size))
    return model_lib.KVCache(kv.k, kv.v, valid if kv.valid is None else valid & kv.valid)


@dataclasses.dataclass(frozen=True)
class ContextReuse:
    """The static row sets of a cached decoder and its two kinds of evaluation.

    target_rows int[T] (the layout's target positions, in order), active_rows int[A] (recomputed by each
    cached step: targets + refresh window, sorted), context_rows int[C] (the rest), target_in_active
    int[T] (where each target sits among the active rows). With refresh_blocks: action_span (start of
    the first action span in the target vector, block index int32[T_a] of its positions), or None for
    layouts without one.
    """

    backbone: Backbone
    target_rows: np.ndarray
    active_rows: np.ndarray
    context_rows: np.ndarray
    target_in_active: np.ndarray
    refresh_blocks: bool
    action_span: tuple[int, np.ndarray] | None = None

    @classmethod
    def plan(cls, backbone: Backbone, layout: DecodeLayout, settings: DecodeSettings) -> "ContextReuse":
        if backbone.forward_kv is None or backbone.forward_into_cache is None:
            raise ValueError("DecodeSettings.cache='prefix' needs a Backbone with forward_kv and forward_into_cache")
        target_rows = layout.target_positions()
        active_rows = layout.active_positions(settings.refresh_window)
        context_rows = layout.context_positions(settings.refresh_window)
        if context_rows.size == 0:
            raise ValueError(f"layout {layout.name}: refresh_window={settings.refresh_window} leaves no context "
                             "to cache")
        action_span, offset = None, 0
        for span in layout.targets:
            if span.modality == Modality.ACTION and action_span is None:
                action_span = offset, schedules.block_ids(span.length, settings.action.block_len)
            offset += span.length
        return cls(backbone, target_rows, active_rows, context_rows,
                   np.searchsorted(active_rows, target_rows).astype(np.int32), settings.refresh_blocks, action_span)

    def full_forward(self, params, tokens):
        """tokens int32[B, L] -> (target hidden [B, T, D], the context cache of this sequence)."""
        hidden, kv = self.backbone.hidden_at_and_kv(params, tokens, self.target_rows)
        return hidden, mask_to_context(kv, self.context_rows)

    def cached_step(self, params, tokens, cache):
        """Recompute the active rows over the cache -> (target hidden [B, T, D], the updated cache)."""
        hidden, cache = self.backbone.forward_into_cache(params, tokens[:, self.active_rows], self.active_rows, cache)
        return hidden[:, self.target_in_active], cache

    def action_block(self, masked):
        """masked bool[B, T] (targets still [MASK]) -> int32[B]: each row's current action block (its
        first block with a masked position), -1 for every row without an action span."""
        if self.action_span is None:
            return jnp.full((masked.shape[0],), -1, jnp.int32)
        offset, block_ids = self.action_span
        m = masked[:, offset:offset + block_ids.size]
        blocks = jnp.asarray(block_ids)
        return jnp.min(jnp.where(m, blocks, blocks.shape[0]), axis=-1)

    def loop_carry(self, cache, masked):
        """What the decode loop carries: the cache, and with refresh_blocks the action block it was built at."""
        return (cache, self.action_block(masked)) if self.refresh_blocks else cache

    def step(self, params, tokens, masked, carry):
        """One later evaluation of tokens int32[B, L] with targets `masked` -> (target hidden, next carry)."""
        if not self.refresh_blocks:
            return self.cached_step(params, tokens, carry)
        cache, cache_block = carry
        block = self.action_block(masked)
        hidden, cache = jax.lax.cond(jnp.any(block != cache_block),
                                     lambda c: self.full_forward(params, tokens),
                                     lambda c: self.cached_step(params, tokens, c), cache)
        return hidden, (cache, block)
