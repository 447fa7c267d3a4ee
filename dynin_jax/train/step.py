"""Jitted pieces of one optimizer update: a gradient function per objective layout, gradient
accumulation and the optimizer apply. Each objective has a static layout, so each jits once.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.experimental import multihost_utils

from dynin_jax import model as model_lib
from dynin_jax.model.partitioning import activation_sharding
from dynin_jax.objectives import (LayoutSpec, Objective, corrupt, expected_bin_mae, mdm_loss,
                                  target_vocab_range)
from dynin_jax.tokens import TokenSpace


@dataclasses.dataclass(frozen=True)
class LossSettings:
    num_bins: int
    bin_mae_beta: float
    mask_eps: float


def request_loss(graphdef, params, batch, key, layout: LayoutSpec, space: TokenSpace,
                 settings: LossSettings, head_slice: jax.Array | None = None):
    """Loss of one objective request (paper eq. stage1_loss inner term) and its metrics.

    batch: tokens int32[B, L], attn_mask bool[B, L] (absent: every position attended, see
      `without_full_attn_mask`), action_norm f32[B, action_len],
      action_norm_valid bool[B] (False where an example carries no normalized action target).
    head_slice: head/kernel[:, vs:ve] of the target's vocabulary, to use in place of the one in
      `params` (then the gradient reaches the head through this argument only).
    Returns (L_MDM + 1[PO] beta L_bin, metrics).
    """
    target = layout.target
    sl = slice(target.start, target.start + target.length)
    vs, ve = target_vocab_range(layout, space, settings.num_bins)
    c = corrupt(key, batch["tokens"], layout, space.mask_id, eps=settings.mask_eps)
    hidden = model_lib.apply(graphdef, params, c.tokens, batch.get("attn_mask"), return_logits=False,
                             return_hidden=True)
    if head_slice is None:
        head_slice = model_lib.head_kernel_slice(params, vs, ve)
    logits = model_lib.project_with_head(hidden[:, sl], head_slice)
    labels = batch["tokens"][:, sl] - vs
    loss_mask = c.loss_mask[:, sl]
    mdm = mdm_loss(logits, labels, loss_mask, c.rho)
    correct = (jnp.argmax(logits, -1) == labels) & loss_mask
    metrics = {"mdm": mdm, "acc": correct.sum() / jnp.maximum(loss_mask.sum(), 1)}
    total = mdm
    if layout.objective == Objective.PO and settings.bin_mae_beta > 0:
        valid = loss_mask & batch["action_norm_valid"][:, None]
        bin_mae = expected_bin_mae(logits, batch["action_norm"], valid)
        metrics["bin_mae"] = bin_mae
        total = total + settings.bin_mae_beta * bin_mae
    metrics["loss"] = total
    return total, metrics


def without_full_attn_mask(batch: dict[str, np.ndarray],
                           all_processes: Callable[[bool], bool] | None = None) -> dict[str, np.ndarray]:
    """The host batch without its `attn_mask` where that mask is all True (nothing padded or hidden),
    else the batch as it is. The model then runs attention with no mask at all, which on cuDNN is the
    unmasked kernel instead of the PADDING one (see benchmarks/RESULTS.md); the grad fns compile once
    per batch structure. Every process of a multi-process run must make the same choice (they run one
    program): `all_processes(local) -> global` combines the local answers (default: all of
    `process_allgather` when there is more than one process)."""
    if "attn_mask" not in batch:
        return batch
    full = bool(np.all(batch["attn_mask"]))
    if all_processes is None and jax.process_count() > 1:
        all_processes = all_processes_agree
    if all_processes is not None:
        full = bool(all_processes(full))
    return {k: v for k, v in batch.items() if k != "attn_mask"} if full else batch


def all_processes_agree(local: bool) -> bool:
    """True where `local` is True on every process (one host all-gather)."""
    return bool(np.all(multihost_utils.process_allgather(np.asarray(local))))


def make_grad_fn(graphdef, layout: LayoutSpec, space: TokenSpace, settings: LossSettings,
                 mesh=None, activation_rules=None, param_shardings=None) -> Callable:
    """(params, acc, batch, key, micro_step, request, weight) -> (acc + grads * weight, metrics), jitted
    once per layout. The masking key is fold_in(fold_in(key, micro_step), request), derived on device.

    acc is the running gradient sum of the update (params' tree, dtypes and shardings; start it with
    `zero_grads`) and is donated: the sum is updated in place, so an update holds one gradient-sized
    buffer, where adding a separate gradient to it would hold two (1b, batch 16: the mixed schedule
    did not fit an H100 that way).

    The loss sees only head/kernel[:, vs:ve] of the target's vocabulary, so the head's gradient is
    added into that slice of the sum in place instead of padding it to [D, V] and adding the whole
    matrix (1b: 1.1 GB read and written per request for PO, WM and GP).

    With a mesh, calls run inside `activation_sharding` so the model's logical activation
    constraints are placed when the function is traced."""
    vs, ve = target_vocab_range(layout, space, settings.num_bins)

    def fn(params, acc, batch, key, micro_step, request, weight):
        key = jax.random.fold_in(jax.random.fold_in(key, micro_step), request)

        def loss(p, head_slice):
            total, metrics = request_loss(graphdef, p, batch, key, layout, space, settings, head_slice)
            return weight * total, metrics
        head_slice = model_lib.head_kernel_slice(params, vs, ve)
        (_, metrics), (grads, d_head) = jax.value_and_grad(loss, argnums=(0, 1), has_aux=True)(params, head_slice)
        # grads' head leaf is all zeros (the loss never read it): XLA drops it from `acc + grads`
        total = jax.tree.map(jnp.add, acc, grads)

        def add_head(path, x):
            if model_lib.param_path(path) != "head/kernel":
                return x
            old = jax.lax.slice_in_dim(x, vs, ve, axis=1)
            return jax.lax.dynamic_update_slice_in_dim(x, old + d_head.astype(x.dtype), vs, axis=1)
        return jax.tree_util.tree_map_with_path(add_head, total), metrics

    kw = {"donate_argnums": 1}
    if param_shardings is not None:
        kw["out_shardings"] = (param_shardings, None)
    jitted = jax.jit(fn, **kw)
    if mesh is None:
        return jitted

    def call(*args):
        with activation_sharding(mesh, activation_rules):
            return jitted(*args)
    call.jitted = jitted  # for .lower(...) (memory reports); lower inside activation_sharding
    return call


def zero_grads(param_shardings=None) -> Callable:
    """jit(params -> zeros of the same tree, dtypes and shardings): the start of an update's gradient sum."""
    kw = {} if param_shardings is None else {"out_shardings": param_shardings}
    return jax.jit(lambda params: jax.tree.map(jnp.zeros_like, params), **kw)


def make_apply_fn(tx: optax.GradientTransformation, lr_schedule: optax.Schedule, *,
                  opt_shardings=None, offload_opt_state: bool = False) -> Callable:
    """jit((params, opt_state, grads, step) -> (params, opt_state, {grad_norm, lr})), donating the
    params and optimizer state (the grads have no output of their shape left to alias).

    offload_opt_state: the optimizer state lives in pinned host memory between updates
    (`opt_shardings` carry memory_kind='pinned_host'); it is moved to the device for the update
    and back, trading PCIe traffic for device memory.
    """

    def fn(params, opt_state, grads, step):
        if offload_opt_state:
            opt_state = jax.device_put(opt_state, jax.tree.map(
                lambda s: s.with_memory_kind("device"), opt_shardings))
        gnorm = jnp.sqrt(sum(jnp.sum(jnp.square(g)) for g in jax.tree.leaves(grads)))
        updates, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, {"grad_norm": gnorm,
                                                                 "lr": lr_schedule(step)}

    kw = {}
    if offload_opt_state:
        if opt_shardings is None:
            raise ValueError("offload_opt_state=True needs opt_shardings (pinned_host NamedShardings)")
        kw["out_shardings"] = (None, opt_shardings, None)
    return jax.jit(fn, donate_argnums=(0, 1), **kw)
