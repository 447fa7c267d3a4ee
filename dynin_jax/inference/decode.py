"""Reverse masked-diffusion decoding of the target spans of a layout (paper §3.4-3.5, SPEC §7).

One jitted program per (layout, settings): the target spans start as [MASK]; every step is one
backbone evaluation that predicts all target positions, restricted per span to its vocabulary
(actions: the first B_A bins; vision: the vision block; text: the text block without [MASK]), and
commits tokens by the span's schedule (`decode_settings.SpanSchedule`):

    action  'base'      `tokens_per_step` most confident per step (LLaDA; 1 of 35 per step in the paper)
            'threshold' conf >= tau inside the current block, at least the best (Fast-dLLM / dInfer);
                        block_len 1, 7 or 35 over the time-major chunk, left to right
    vision  'cosine'    MaskGIT cosine schedule over `steps` steps
    text    'threshold' (or 'base') like actions
    action  'controller' a learned count-and-position remasking controller (paper §4.3.3, SPEC §8;
                        `dynin_jax.inference.controller`): `make_decoder(..., controller=...)` and the
                        controller's parameters as a runtime argument of the program

The loop is a `lax.while_loop` that runs until no target is masked (step cap: the worst case of the
schedules), with no host round trip per step. With `cache='prefix'` the first step is a full forward
and later steps recompute only the targets over the context cache (`context_cache`, approximate);
`cache='none'` is exact (a full forward every step).

Typical use:
    decode = make_decoder(model_backbone(graphdef), layout, space, DecodeSettings.preset("bl7"),
                          num_bins=32)
    result = decode(params, tokens, jax.random.key(0))      # tokens: int32[B, L] with [MASK] targets
    result = decode(params, tokens, key, controller_params)  # schedule 'controller'
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable, NamedTuple, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from dynin_jax.inference import schedules
from dynin_jax.inference.backbone import Backbone
from dynin_jax.inference.context_cache import ContextReuse
from dynin_jax.inference.decode_settings import DecodeSettings, SpanSchedule, max_steps
from dynin_jax.inference.layouts import DecodeLayout
from dynin_jax.objectives.layouts import Span
from dynin_jax.tokens import Modality, TokenSpace

# Decode programs compile with cuBLAS for every GEMM: a step multiplies a few rows (35 per sequence) by
# every weight, and XLA's Triton GEMMs read the weights at well under half cuBLAS's rate there. Training
# keeps the Triton GEMMs (faster at its shapes).
DECODE_COMPILER_OPTIONS = {"xla_gpu_enable_triton_gemm": False}


class ActionController(Protocol):
    """The commitment rule of schedule 'controller' (implemented by `dynin_jax.inference.controller`).

    __call__(controller_params, hidden f32[B, T, D], probs f32[B, T, V], masked bool[B, T], step int32[],
             key) -> (commit bool[B, T], record)
    hidden: the backbone's final hidden states at the action positions; probs: the restricted
    categorical distributions of this step; step: 0-based evaluation index. `record` is a pytree of
    per-row arrays [B, ...]; when `trace` is true the decoder keeps one per step in
    `DecodeResult.trace` (leaves [max_steps, B, ...], zeros where the step did not run).
    """

    trace: bool

    def __call__(self, controller_params, hidden, probs, masked, step, key): ...


class SpanOutput(NamedTuple):
    """tokens int32[B, T] (global ids); confidence f32[B, T] (probability of the committed token when
    it was committed); commit_step int32[B, T] (0-based evaluation index); probs f32[B, T, V]: the
    restricted distribution at the commit step (action spans: the frozen base-Policy distributions
    of eq. base_policy_distribution), None for other spans."""

    tokens: jax.Array
    confidence: jax.Array
    commit_step: jax.Array
    probs: jax.Array | None


class DecodeResult(NamedTuple):
    """tokens int32[B, L] (decoded sequence); spans {target name: SpanOutput}; evals int32[B]
    (backbone evaluations until the row's targets were all committed); loop_evals int32[] (what
    the batched program ran: the max over rows); trace: the controller's per-step records (schedule
    'controller' with `controller.trace`), else None."""

    tokens: jax.Array
    spans: dict
    evals: jax.Array
    loop_evals: jax.Array
    trace: Any = None


@dataclasses.dataclass(frozen=True)
class _SpanPlan:
    span: Span
    offset: int            # start inside the concatenated target vector
    vocab: tuple[int, int]
    schedule: SpanSchedule
    keep_probs: bool
    exclude_mask: bool      # text spans: the text block holds [MASK] itself
    cosine_table: np.ndarray | None

    @property
    def target_slice(self) -> slice:
        """This span's part of the concatenated target vector."""
        return slice(self.offset, self.offset + self.span.length)


def span_vocab(span: Span, space: TokenSpace, num_bins: int) -> tuple[int, int]:
    """[start, stop) of the head slice for a target span (actions: the B_A active bins)."""
    if span.modality == Modality.ACTION:
        return space.action_range(num_bins)
    return space.range(span.modality)


def _plans(layout: DecodeLayout, space: TokenSpace, settings: DecodeSettings, num_bins: int):
    plans, offset = [], 0
    for s in layout.targets:
        sch = settings.schedule_for(s)
        table = schedules.cosine_remaining(s.length, sch.steps) if sch.kind == "cosine" else None
        plans.append(_SpanPlan(s, offset, span_vocab(s, space, num_bins), sch, s.modality == Modality.ACTION,
                               s.modality == Modality.TEXT, table))
        offset += s.length
    return plans


@dataclasses.dataclass(frozen=True)
class _Program:
    """Everything static about one decode program (the closure of its jitted function)."""

    backbone: Backbone
    space: TokenSpace
    plans: tuple[_SpanPlan, ...]
    target_rows: np.ndarray         # int[T]: the layout's target positions, in plan order
    cap: int                        # step cap of the loop
    reuse: ContextReuse | None      # None: cache='none', a full forward every step
    controller: ActionController | None
    tracing: bool                   # keep the controller's record of every step


class _State(NamedTuple):
    """The decode loop's state over the T target positions (concatenated spans) of B rows."""

    step: jax.Array          # int32[]: evaluations run so far
    tokens: jax.Array        # int32[B, L]
    masked: jax.Array        # bool[B, T]: still [MASK]
    confidence: jax.Array    # f32[B, T]: at the commit step
    commit_step: jax.Array   # int32[B, T], -1 until committed
    probs: tuple             # per span: f32[B, T_s, V_s] at the commit step (action spans), else f32[0]
    evals: jax.Array         # int32[B]: evaluations until the row had no masked target
    key: jax.Array


def _initial_state(prog: _Program, tokens, key) -> _State:
    b, n_tgt = tokens.shape[0], int(prog.target_rows.size)
    probs = tuple(jnp.zeros((b, p.span.length, p.vocab[1] - p.vocab[0]) if p.keep_probs else (0,), jnp.float32)
                  for p in prog.plans)
    return _State(jnp.int32(0), tokens, tokens[:, prog.target_rows] == prog.space.mask_id,
                  jnp.zeros((b, n_tgt), jnp.float32), jnp.full((b, n_tgt), -1, jnp.int32), probs,
                  jnp.zeros((b,), jnp.int32), key)


def _sample(logits, key, temperature: float):
    """-> (ids relative to the slice int32[B, T], conf f32[B, T], probs f32[B, T, V])."""
    probs = jax.nn.softmax(logits.astype(jnp.float32), axis=-1)
    if temperature > 0:
        g = jax.random.gumbel(key, logits.shape, jnp.float32)
        ids = jnp.argmax(logits.astype(jnp.float32) / temperature + g, axis=-1)
    else:
        ids = jnp.argmax(logits, axis=-1)
    conf = jnp.take_along_axis(probs, ids[..., None], axis=-1)[..., 0]
    return ids.astype(jnp.int32), conf, probs


def _rule_commit(plan: _SpanPlan, conf, masked, step, key):
    """bool[B, T]: the positions a fixed schedule (base, threshold, cosine) commits this step."""
    sch = plan.schedule
    if sch.kind == "threshold":
        return schedules.threshold_commit(conf, masked, tau=sch.tau, block_len=sch.block_len)
    if sch.kind == "base":
        return schedules.count_commit(conf, masked, sch.tokens_per_step, block_len=sch.block_len)
    if sch.temperature > 0:
        ratio = jnp.minimum(step + 1, sch.steps) / sch.steps
        conf = conf + sch.temperature * (1.0 - ratio) * jax.random.gumbel(key, conf.shape, jnp.float32)
    return schedules.cosine_commit(conf, masked, step, plan.cosine_table)


def _span_step(prog: _Program, plan: _SpanPlan, params, hidden, masked, step, sample_key, commit_key, cparams):
    """One span's part of a step: hidden [B, T_s, D] of its positions, masked bool[B, T_s] ->
    (ids relative to the vocab slice, conf, probs, commit bool[B, T_s] within masked, controller record)."""
    lo, hi = plan.vocab
    logits = prog.backbone.head(params, hidden, lo, hi)
    if plan.exclude_mask and lo <= prog.space.mask_id < hi:
        logits = logits.at[..., prog.space.mask_id - lo].set(-jnp.inf)
    ids, conf, probs = _sample(logits, sample_key, plan.schedule.temperature)
    if plan.schedule.kind == "controller":
        commit, record = prog.controller(cparams, hidden, probs, masked, step, commit_key)
        return ids, conf, probs, commit & masked, record
    return ids, conf, probs, _rule_commit(plan, conf, masked, step, commit_key) & masked, None


def _commit_step(prog: _Program, params, state: _State, hidden_t, cparams):
    """Logits -> sample -> commit for every span, from the target hidden [B, T, D] -> (the next state, the
    controller's record of this step or None)."""
    record = None
    key, *span_keys = jax.random.split(state.key, 1 + 2 * len(prog.plans))
    any_before = jnp.any(state.masked, axis=-1)
    new_tok_t = state.tokens[:, prog.target_rows]
    new_masked, new_conf, new_step, new_probs = [], [], [], []
    for i, p in enumerate(prog.plans):
        sl = p.target_slice
        m = state.masked[:, sl]
        ids, conf, probs, commit, rec = _span_step(prog, p, params, hidden_t[:, sl], m, state.step,
                                                   span_keys[2 * i], span_keys[2 * i + 1], cparams)
        record = rec if rec is not None else record
        new_tok_t = new_tok_t.at[:, sl].set(jnp.where(commit, ids + p.vocab[0], new_tok_t[:, sl]))
        new_masked.append(m & ~commit)
        new_conf.append(jnp.where(commit, conf, state.confidence[:, sl]))
        new_step.append(jnp.where(commit, state.step, state.commit_step[:, sl]))
        new_probs.append(jnp.where(commit[..., None], probs, state.probs[i]) if p.keep_probs else state.probs[i])
    return _State(state.step + 1, state.tokens.at[:, prog.target_rows].set(new_tok_t),
                  jnp.concatenate(new_masked, axis=1), jnp.concatenate(new_conf, axis=1),
                  jnp.concatenate(new_step, axis=1), tuple(new_probs),
                  jnp.where(any_before, state.step + 1, state.evals), key), record


def _first_evaluation(prog: _Program, params, tokens):
    """Step 0 is always a full forward (it also builds the context cache) -> (target hidden, cache or ())."""
    if prog.reuse is None:
        return prog.backbone.hidden_at(params, tokens, prog.target_rows), ()
    return prog.reuse.full_forward(params, tokens)


def _later_evaluation(prog: _Program, params, state: _State, carry):
    """Steps 1...: a full forward, or the targets recomputed over the carried cache -> (target hidden, carry)."""
    if prog.reuse is None:
        return prog.backbone.hidden_at(params, state.tokens, prog.target_rows), carry
    return prog.reuse.step(params, state.tokens, state.masked, carry)


def _write_trace(prog: _Program, buf, record, step):
    if not prog.tracing:
        return buf
    return jax.tree.map(lambda b, r: b.at[step].set(r.astype(b.dtype)), buf, record)


def _result(prog: _Program, state: _State, trace) -> DecodeResult:
    spans = {p.span.name: SpanOutput(state.tokens[:, p.span.slice], state.confidence[:, p.target_slice],
                                     state.commit_step[:, p.target_slice], state.probs[i] if p.keep_probs else None)
             for i, p in enumerate(prog.plans)}
    return DecodeResult(state.tokens, spans, state.evals, state.step, trace if prog.tracing else None)


def _decode(prog: _Program, params, tokens, key, cparams=None) -> DecodeResult:
    """The decode program: the first evaluation, then the while_loop until no target is masked."""
    tokens = tokens.astype(jnp.int32)
    start = _initial_state(prog, tokens, key)
    hidden_t, cache = _first_evaluation(prog, params, tokens)
    state, record = _commit_step(prog, params, start, hidden_t, cparams)
    trace = ()
    if prog.tracing:  # one record per step; zeros where a step did not run
        trace = jax.tree.map(lambda r: jnp.zeros((prog.cap,) + r.shape, r.dtype), record)
        trace = _write_trace(prog, trace, record, 0)
    # the cache was built from the tokens before the first commit: with refresh_blocks, at their action block
    carry = () if prog.reuse is None else prog.reuse.loop_carry(cache, start.masked)

    def cond(loop):
        st = loop[0]
        return (st.step < prog.cap) & jnp.any(st.masked)

    def body(loop):
        st, carry, buf = loop
        hidden_t, carry = _later_evaluation(prog, params, st, carry)
        new_st, rec = _commit_step(prog, params, st, hidden_t, cparams)
        return new_st, carry, _write_trace(prog, buf, rec, st.step)

    state, _, trace = jax.lax.while_loop(cond, body, (state, carry, trace))
    return _result(prog, state, trace)


def make_decoder(backbone: Backbone, layout: DecodeLayout, space: TokenSpace, settings: DecodeSettings, *,
                 num_bins: int, controller: ActionController | None = None,
                 compiler_options: dict | None = DECODE_COMPILER_OPTIONS) -> "Decoder":
    """The jitted decode program of one layout: (params, tokens int32[B, L], key[, controller_params])
    -> DecodeResult.

    tokens hold the visible context and [MASK] (or already fixed ids) in the target spans; positions
    of a target span that are not [MASK] are kept as they are. controller: the commitment rule of
    action spans under schedule 'controller' (its parameters are an argument of every call).
    compiler_options: XLA options of the compiled program (default: cuBLAS GEMMs, see above).
    """
    plans = tuple(_plans(layout, space, settings, num_bins))
    uses_controller = any(p.schedule.kind == "controller" for p in plans)
    if uses_controller and controller is None:
        raise ValueError(f"layout {layout.name}: DecodeSettings.action.kind='controller' needs "
                         "make_decoder(..., controller=...) (a dynin_jax.inference.controller schedule)")
    reuse = ContextReuse.plan(backbone, layout, settings) if settings.cache == "prefix" else None
    cap = max_steps(layout, settings)
    prog = _Program(backbone, space, plans, layout.target_positions(), cap, reuse, controller,
                    tracing=uses_controller and bool(getattr(controller, "trace", False)))
    return Decoder(jax.jit(functools.partial(_decode, prog), compiler_options=compiler_options), layout, settings,
                   cap, uses_controller)


@dataclasses.dataclass(frozen=True)
class Decoder:
    """A compiled decode program: `decoder(params, tokens, key[, controller_params]) -> DecodeResult`."""

    fn: Callable[..., DecodeResult]
    layout: DecodeLayout
    settings: DecodeSettings
    max_steps: int
    uses_controller: bool = False

    def __call__(self, params, tokens, key, controller_params=None) -> DecodeResult:
        tokens = jnp.asarray(tokens)
        if tokens.ndim != 2 or tokens.shape[1] != self.layout.length:
            raise ValueError(f"decode[{self.layout.name}]: tokens must be int32[B, {self.layout.length}], "
                             f"got shape {tuple(tokens.shape)}")
        if self.uses_controller and controller_params is None:
            raise ValueError(f"decode[{self.layout.name}]: schedule 'controller' needs controller_params")
        return self.fn(params, tokens, key, controller_params if self.uses_controller else None)
