"""Reverse masked-diffusion decoding of the target spans of a layout (paper §3.4-3.5, SPEC §7).

One jitted program per (layout, settings): the target spans start as [MASK]; every step is one
backbone evaluation that predicts all target positions, restricted per span to its vocabulary
(actions: the first B_A bins; vision: the vision block; text: the text block without [MASK]), and
commits tokens by the span's schedule:

    action  'base'      `tokens_per_step` most confident per step (LLaDA; 1 of 35 per step in the paper)
            'threshold' conf >= tau inside the current block, at least the best (Fast-dLLM / dInfer);
                        block_len 1, 7 or 35 over the time-major chunk, left to right
    vision  'cosine'    MaskGIT cosine schedule over `steps` steps
    text    'threshold' (or 'base') like actions
    action  'controller' a learned count-and-position remasking controller (paper §4.3.3, SPEC §8;
                        `dynin_jax.rl.controller`): `make_decoder(..., controller=...)` and the
                        controller's parameters as a runtime argument of the program

The loop is a `lax.while_loop` that runs until no target is masked (step cap: the worst case of the
schedules), with no host round trip per step.

Context reuse (`cache='prefix'`): the first step is a full forward that also returns the K/V of
every position; the K/V of the context positions (everything outside the targets and the optional
`refresh_window`) are kept, and each later step recomputes only the targets (plus window) attending
to them. The model is bidirectional, so this is approximate: the cached context rows were computed
with the targets fully masked. `refresh_blocks=True` recomputes the cache with a full forward at
each new action block; `cache='none'` is exact (a full forward every step).

Typical use:
    decode = make_decoder(model_backbone(graphdef), layout, space, DecodeSettings.preset("bl7"),
                          num_bins=32)
    result = decode(params, tokens, jax.random.key(0))      # tokens: int32[B, L] with [MASK] targets
    result = decode(params, tokens, key, controller_params)  # schedule 'controller'
"""

from __future__ import annotations

import dataclasses
import difflib
from typing import Any, Callable, NamedTuple, Protocol

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from dynin_jax import model as model_lib
from dynin_jax.inference import schedules
from dynin_jax.inference.layouts import DecodeLayout
from dynin_jax.objectives.layouts import Span
from dynin_jax.tokens import Modality, TokenSpace

SCHEDULE_KINDS = ("base", "threshold", "cosine", "controller")
CACHE_MODES = ("none", "prefix")


def _closest(name, options) -> str:
    close = difflib.get_close_matches(str(name), list(options), n=1)
    return f"; did you mean {close[0]!r}?" if close else ""


@dataclasses.dataclass(frozen=True)
class SpanSchedule:
    """How one kind of target span is committed.

    kind: 'base' | 'threshold' | 'cosine' | 'controller' (actions only: a learned remasking
    controller decides each step; see `ActionController`). tokens_per_step: base. tau: threshold (in (0, 1]).
    block_len: base / threshold block length (0 = the whole span). steps: cosine.
    temperature: 0 = argmax, else Gumbel-max sampling from softmax(logits / temperature); the
    confidence is always the untempered probability of the chosen token (LLaDA). For cosine spans
    with temperature > 0 the confidence also gets Gumbel noise scaled by temperature * (1 - k/S)
    (MaskGIT `mask_by_random_topk`).
    """

    kind: str = "threshold"
    tokens_per_step: int = 1
    tau: float = 0.9
    block_len: int = 0
    steps: int = 8
    temperature: float = 0.0

    def __post_init__(self):
        if self.kind not in SCHEDULE_KINDS:
            raise ValueError(f"SpanSchedule.kind={self.kind!r} must be one of {SCHEDULE_KINDS}"
                             f"{_closest(self.kind, SCHEDULE_KINDS)}")
        if self.tokens_per_step < 1:
            raise ValueError(f"SpanSchedule.tokens_per_step={self.tokens_per_step} must be >= 1")
        if not 0.0 < self.tau <= 1.0:
            raise ValueError(f"SpanSchedule.tau={self.tau} must be in (0, 1]")
        if self.block_len < 0 or self.steps < 1:
            raise ValueError(f"SpanSchedule.block_len={self.block_len} must be >= 0 and steps={self.steps} >= 1")
        if self.temperature < 0:
            raise ValueError(f"SpanSchedule.temperature={self.temperature} must be >= 0")


ACTION_PRESETS = {
    "base": SpanSchedule("base", tokens_per_step=1, block_len=0),
    "bl1": SpanSchedule("threshold", tau=0.9, block_len=1),
    "bl7": SpanSchedule("threshold", tau=0.9, block_len=7),
    "bl35": SpanSchedule("threshold", tau=0.9, block_len=35),
    "controller": SpanSchedule("controller"),
}


@dataclasses.dataclass(frozen=True)
class DecodeSettings:
    """Schedules per span modality and the context-reuse mode.

    cache: 'none' (exact: full forward every step) | 'prefix' (context K/V computed once per query).
    refresh_window: context positions on each side of each target span recomputed every step.
    refresh_blocks: with cache='prefix', rebuild the cache by a full forward at each new action block.
    """

    action: SpanSchedule = ACTION_PRESETS["bl7"]
    vision: SpanSchedule = SpanSchedule("cosine", steps=8)
    text: SpanSchedule = SpanSchedule("threshold", tau=0.9, block_len=0)
    cache: str = "prefix"
    refresh_window: int = 0
    refresh_blocks: bool = False

    def __post_init__(self):
        if self.cache not in CACHE_MODES:
            raise ValueError(f"DecodeSettings.cache={self.cache!r} must be one of {CACHE_MODES}"
                             f"{_closest(self.cache, CACHE_MODES)}")
        if self.refresh_window < 0:
            raise ValueError(f"DecodeSettings.refresh_window={self.refresh_window} must be >= 0")
        if self.vision.kind != "cosine":
            raise ValueError(f"DecodeSettings.vision.kind={self.vision.kind!r}: vision spans use 'cosine'")
        if self.action.kind == "cosine":
            raise ValueError("DecodeSettings.action.kind='cosine': action spans use 'base', 'threshold' "
                             "or 'controller'")
        if self.text.kind == "controller":
            raise ValueError("DecodeSettings.text.kind='controller': the remasking controller decodes action spans")

    @classmethod
    def preset(cls, name: str, **overrides) -> "DecodeSettings":
        """'base' (1 token per step), 'bl1', 'bl7', 'bl35' (threshold 0.9 with that block length),
        'controller' (the learned remasking controller; needs `make_decoder(..., controller=)`)."""
        if name not in ACTION_PRESETS:
            raise ValueError(f"unknown decode preset {name!r}; expected one of {sorted(ACTION_PRESETS)}"
                             f"{_closest(name, ACTION_PRESETS)}")
        return cls(action=ACTION_PRESETS[name], **overrides)

    def replace(self, **kw) -> "DecodeSettings":
        return dataclasses.replace(self, **kw)

    def schedule_for(self, span: Span) -> SpanSchedule:
        if span.modality == Modality.ACTION:
            return self.action
        if span.modality == Modality.VISION:
            return self.vision
        if span.modality == Modality.TEXT:
            return self.text
        raise ValueError(f"no decode schedule for span {span.name!r} of modality {span.modality}")


@dataclasses.dataclass(frozen=True)
class Backbone:
    """What decoding needs from the model (the real one: `model_backbone`; tests pass fakes).

    forward(params, tokens int32[B, L]) -> hidden [B, L, D]
    head(params, hidden [B, T, D], start, stop) -> logits f32[B, T, stop - start]
    forward_kv(params, tokens) -> (hidden [B, L, D], KVCache over L' >= L rows: the L tokens', then any
        padding rows, which its `valid` marks False)                           (cache='prefix' only)
    forward_context(params, tokens [B, A], positions int32[A], cache) -> hidden [B, A, D]
    takes_rows: forward and forward_kv also accept `rows=` (static int[R]) and then return hidden
        [B, R, D] for those rows only (the real model skips work no other row needs).
    forward_into_cache(params, tokens [B, A], positions int32[A], cache) -> (hidden [B, A, D], cache'):
        instead of forward_context when set: the cache has rows for the A positions (unmarked as keys),
        each layer writes their K/V there and attends over the whole cache; the decoder carries it.
    """

    forward: Callable[..., jax.Array]
    head: Callable[..., jax.Array]
    forward_kv: Callable[..., Any] | None = None
    forward_context: Callable[..., jax.Array] | None = None
    takes_rows: bool = False
    forward_into_cache: Callable[..., Any] | None = None

    def hidden_at(self, params, tokens, rows) -> jax.Array:
        """forward's hidden at static rows int[R] -> [B, R, D]."""
        if self.takes_rows:
            return self.forward(params, tokens, rows=rows)
        return self.forward(params, tokens)[:, rows]

    def hidden_at_and_kv(self, params, tokens, rows):
        """forward_kv with hidden at static rows int[R] only -> (hidden [B, R, D], KVCache)."""
        if self.takes_rows:
            return self.forward_kv(params, tokens, rows=rows)
        hidden, kv = self.forward_kv(params, tokens)
        return hidden[:, rows], kv


# Decode programs compile with cuBLAS for every GEMM. A step multiplies a few rows (35 per sequence) by
# every weight; XLA's Triton GEMMs reached ~0.9 TB/s on that chain against ~2.4 TB/s for cuBLAS on an
# H100 (benchmarks/skinny_layers.py; 8b cached step 17.6 -> 7.6 ms, RESULTS.md, tenth session).
DECODE_COMPILER_OPTIONS = {"xla_gpu_enable_triton_gemm": False}


CACHED_ATTENTION = ("two_part", "in_place")


def _row_padding(length: int, multiple: int) -> int:
    return (-length) % multiple if multiple > 1 else 0


# The cached steps' attention on a GPU (in-place cache): one Pallas kernel per layer, 64-row key blocks, 8 key
# splits per head (8b, H100: 6.69 -> 6.25 ms per step; H200: 5.35 -> 4.85 ms; benchmarks/RESULTS.md).
GPU_CACHE_KERNEL = "pallas:64x8"


def cached_step_attention(impl: str | None, head_dim: int, in_place: bool, backend: str | None = None) -> str | None:
    """Resolve model_backbone's context_attention_impl. "auto": the Pallas cache kernel for in-place cached
    steps on a GPU (head_dim a power of two >= 16), else XLA's softmax (it beat cuDNN for a few query rows
    over a long cache; off the GPU the kernel would only be interpreted). Other values pass through."""
    if impl != "auto":
        return impl
    from dynin_jax.model.cache_attention import fits_triton_dot
    backend = backend or jax.default_backend()
    return GPU_CACHE_KERNEL if backend == "gpu" and in_place and fits_triton_dot(head_dim) else "xla"


def model_backbone(graphdef, *, context_attention_impl: str | None = "auto",
                   fused_projections: bool = False, pad_rows: int = 8,
                   unroll_cached_layers: bool = True, cached_attention: str = "in_place",
                   last_layer_rows: bool = False) -> Backbone:
    """The transformer of `dynin_jax.model` as a Backbone. context_attention_impl: attention kernel of
    the cached steps ("auto": `cached_step_attention`; None = the ModelConfig's; "xla", "cudnn", or for
    in-place steps "pallas[:blocks]"). fused_projections: the decoder's params argument is
    `fused_decode_params(params)` (layer weights in 4 GEMMs per layer instead of 7; same function).
    pad_rows: every forward runs on a token count rounded up to this multiple, the extra rows masked
    out (pads are neither keys nor kept queries; results are those of the unpadded call). XLA pads
    bf16 GEMM operands to multiples of 8 for cuBLAS, once per GEMM and step otherwise (35 -> 40).
    unroll_cached_layers: the cached steps loop over layers in Python instead of `lax.scan` (8b on an
    H100: 7.25 -> 7.04 ms per step; the full forward keeps the config's choice, scan was faster there).
    cached_attention: "in_place" (`forward_into_cache`: cached steps write their K/V into the cache rows of
    their positions and attend over the whole cache with one softmax; 8b on an H100: 6.9 -> 6.4-6.8 ms
    per step) or "two_part" (they attend to the read-only context cache and to their own keys, two
    softmax parts). Same results.
    last_layer_rows: full forwards run the last layer's attention output and MLP on the target rows only
    (`takes_rows`; same results). Off by default: measured slower for the 8b prefill on an H100
    (54.7 vs 52.8 ms), its layer loop costs more than the skipped ~1/32 of the FLOPs saves."""
    if cached_attention not in CACHED_ATTENTION:
        raise ValueError(f"cached_attention={cached_attention!r} must be one of {CACHED_ATTENTION}")
    if fused_projections:
        def kw(p):
            return {"layers": p["layers"]}

        def state(p):
            return p["state"]
    else:
        def kw(p):
            return {}

        def state(p):
            return p

    def step_impl(p, in_place):
        head_dim = nnx.merge(graphdef, state(p)).cfg.head_dim  # at trace time
        return cached_step_attention(context_attention_impl, head_dim, in_place)

    def padded(tokens):
        """tokens [B, T] -> (tokens [B, T + pad], valid bool[B, T + pad] or None, pad)."""
        pad = _row_padding(tokens.shape[1], pad_rows)
        if not pad:
            return tokens, None, 0
        valid = jnp.broadcast_to(jnp.arange(tokens.shape[1] + pad) < tokens.shape[1],
                                 (tokens.shape[0], tokens.shape[1] + pad))
        return jnp.pad(tokens, ((0, 0), (0, pad))), valid, pad

    def out_rows(rows, n, pad):
        """rows of the padded sequence to compute the last layer for: `rows`, then the pad rows (their
        results are dropped) up to a multiple of pad_rows, so its GEMMs need no operand padding."""
        rows = np.asarray(rows, np.int64)
        extra = min(_row_padding(rows.size, pad_rows), pad)
        return np.concatenate([rows, np.arange(n, n + extra)]) if extra else rows

    def forward(p, t, rows=None):
        n = t.shape[1]
        tp, valid, pad = padded(t)
        if rows is not None:  # the K/V-free forward has no row restriction; unused K/V are dropped by XLA
            r = np.asarray(rows)
            h = model_lib.forward_with_kv(graphdef, state(p), tp, valid, out_rows=out_rows(r, n, pad), **kw(p))[0]
            return h[:, :r.size]
        if fused_projections:  # the fused layout has no K/V-free forward; unused K/V are dropped by XLA
            return model_lib.forward_with_kv(graphdef, state(p), tp, valid, **kw(p))[0][:, :n]
        return model_lib.final_hidden(graphdef, p, tp, valid)[:, :n]

    def forward_kv(p, t, rows=None):
        n = t.shape[1]
        tp, valid, pad = padded(t)
        r = None if rows is None else np.asarray(rows)
        hidden, kv = model_lib.forward_with_kv(graphdef, state(p), tp, valid,
                                               out_rows=None if r is None else out_rows(r, n, pad), **kw(p))
        # K/V keep the padded rows (valid False there): slicing would copy them
        return hidden[:, :n if r is None else r.size], kv

    def forward_context(p, t, pos, c):
        n = t.shape[1]
        tp, valid, pad = padded(t)
        if pad:
            pos = jnp.asarray(pos)
            pos = jnp.concatenate([pos, jnp.broadcast_to(pos[..., -1:], pos.shape[:-1] + (pad,))], axis=-1)
        hidden = model_lib.forward_with_context(graphdef, state(p), tp, c, valid, positions=pos,
                                                attention_impl=step_impl(p, False),
                                                scan_layers=False if unroll_cached_layers else None, **kw(p))[0]
        return hidden[:, :n]

    def forward_into_cache(p, t, pos, c):
        n = t.shape[1]
        tp, valid, pad = padded(t)
        pos = np.asarray(pos)
        pos_p = np.concatenate([pos, np.full(pad, pos[-1])]) if pad else pos
        hidden, c = model_lib.forward_into_cache(graphdef, state(p), tp, c, valid, positions=jnp.asarray(pos_p),
                                                 rows=pos, attention_impl=step_impl(p, True),
                                                 scan_layers=False if unroll_cached_layers else None, **kw(p))
        return hidden[:, :n], c

    return Backbone(
        forward=forward,
        head=lambda p, h, lo, hi: model_lib.project_logits(state(p), h, lo, hi),
        forward_kv=forward_kv,
        forward_context=forward_context,
        takes_rows=last_layer_rows,
        forward_into_cache=forward_into_cache if cached_attention == "in_place" else None)


def is_fused_params(params) -> bool:
    """Whether `params` is a `fused_decode_params` result (the params of a fused-projection backbone)."""
    return isinstance(params, dict) and set(params) == {"state", "layers"}


def fused_decode_params(params) -> dict:
    """The params argument of decoders built on `model_backbone(..., fused_projections=True)`:
    {"state": params without per-layer arrays, "layers": `model_lib.fuse_projections(params)`}.
    Builds a new copy of the layer weights; drop `params` afterwards to keep one copy on the device."""
    return {"state": model_lib.without_layer_arrays(params), "layers": model_lib.fuse_projections(params)}


class ActionController(Protocol):
    """The commitment rule of schedule 'controller' (implemented by `dynin_jax.rl.controller`).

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


def max_steps(layout: DecodeLayout, settings: DecodeSettings) -> int:
    """Step cap of the decode loop: the slowest span's worst case."""
    caps = []
    for s in layout.targets:
        sch = settings.schedule_for(s)
        caps.append(schedules.worst_case_steps(sch.kind, s.length, block_len=sch.block_len,
                                               tokens_per_step=sch.tokens_per_step, steps=sch.steps))
    return max(caps)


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


def _commit(plan: _SpanPlan, conf, masked, step, key):
    sch = plan.schedule
    if sch.kind == "controller":
        raise AssertionError("controller spans are committed in make_decoder")
    if sch.kind == "threshold":
        return schedules.threshold_commit(conf, masked, tau=sch.tau, block_len=sch.block_len)
    if sch.kind == "base":
        return schedules.count_commit(conf, masked, sch.tokens_per_step, block_len=sch.block_len)
    if sch.temperature > 0:
        ratio = jnp.minimum(step + 1, sch.steps) / sch.steps
        conf = conf + sch.temperature * (1.0 - ratio) * jax.random.gumbel(key, conf.shape, jnp.float32)
    return schedules.cosine_commit(conf, masked, step, plan.cosine_table)


def _action_block_of(plans, masked_all):
    """int32[B]: current action block per row (for refresh_blocks), -1 without an action span."""
    for p in plans:
        if p.span.modality == Modality.ACTION:
            m = masked_all[:, p.offset:p.offset + p.span.length]
            blocks = jnp.asarray(schedules.block_ids(p.span.length, p.schedule.block_len))
            return jnp.min(jnp.where(m, blocks, blocks.shape[0]), axis=-1)
    return jnp.full((masked_all.shape[0],), -1, jnp.int32)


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
    plans = _plans(layout, space, settings, num_bins)
    uses_controller = any(p.schedule.kind == "controller" for p in plans)
    if uses_controller and controller is None:
        raise ValueError(f"layout {layout.name}: DecodeSettings.action.kind='controller' needs "
                         "make_decoder(..., controller=...) (a dynin_jax.rl.controller schedule)")
    tracing = uses_controller and bool(getattr(controller, "trace", False))
    tgt_idx = layout.target_positions()
    n_tgt = int(tgt_idx.size)
    cap = max_steps(layout, settings)
    use_cache = settings.cache == "prefix"
    if use_cache and (backbone.forward_kv is None or backbone.forward_context is None):
        raise ValueError("DecodeSettings.cache='prefix' needs a Backbone with forward_kv and forward_context")
    act_idx = layout.active_positions(settings.refresh_window)
    ctx_idx = layout.context_positions(settings.refresh_window)
    tgt_in_act = np.searchsorted(act_idx, tgt_idx).astype(np.int32)
    if use_cache and ctx_idx.size == 0:
        raise ValueError(f"layout {layout.name}: refresh_window={settings.refresh_window} leaves no context to cache")

    def full_hidden(params, tokens):
        return backbone.hidden_at(params, tokens, tgt_idx)

    def full_hidden_and_cache(params, tokens):
        hidden, kv = backbone.hidden_at_and_kv(params, tokens, tgt_idx)
        return hidden, context_of(kv)

    def context_of(kv):
        """Every computed row stays in the cache; rows that are not context are masked out as keys.
        Gathering the context rows instead copied the whole K/V once per query (~1 GB each for 8b,
        0.75 ms on an H100); the masked rows cost the cached steps ~2 % more keys."""
        rows = np.zeros(kv.length, bool)
        rows[ctx_idx] = True
        valid = jnp.broadcast_to(jnp.asarray(rows), (kv.k.shape[1], rows.size))
        return model_lib.KVCache(kv.k, kv.v, valid if kv.valid is None else valid & kv.valid)

    in_place = use_cache and backbone.forward_into_cache is not None

    def cached_hidden(params, tokens, cache):
        """-> (target hidden, the cache to use next: updated in place, or the same one)."""
        if in_place:
            hidden, cache = backbone.forward_into_cache(params, tokens[:, act_idx], act_idx, cache)
        else:
            hidden = backbone.forward_context(params, tokens[:, act_idx], act_idx, cache)
        return hidden[:, tgt_in_act], cache

    def commit_step(params, state, hidden_t, cparams=None):
        """Logits -> sample -> commit for every span; returns the new state (without the cache) and
        the controller's record of this step (None without a controller span)."""
        step, tokens, masked, conf_out, step_out, probs_out, evals, key = state
        record = None
        key, *span_keys = jax.random.split(key, 1 + 2 * len(plans))
        any_before = jnp.any(masked, axis=-1)
        new_tok_t = tokens[:, tgt_idx]
        new_masked, new_conf, new_step, new_probs = [], [], [], []
        for i, p in enumerate(plans):
            sl = slice(p.offset, p.offset + p.span.length)
            lo, hi = p.vocab
            logits = backbone.head(params, hidden_t[:, sl], lo, hi)
            if p.exclude_mask and lo <= space.mask_id < hi:
                logits = logits.at[..., space.mask_id - lo].set(-jnp.inf)
            ids, conf, probs = _sample(logits, span_keys[2 * i], p.schedule.temperature)
            m = masked[:, sl]
            if p.schedule.kind == "controller":
                commit, record = controller(cparams, hidden_t[:, sl], probs, m, step, span_keys[2 * i + 1])
                commit = commit & m
            else:
                commit = _commit(p, conf, m, step, span_keys[2 * i + 1]) & m
            new_tok_t = new_tok_t.at[:, sl].set(jnp.where(commit, ids + lo, new_tok_t[:, sl]))
            new_masked.append(m & ~commit)
            new_conf.append(jnp.where(commit, conf, conf_out[:, sl]))
            new_step.append(jnp.where(commit, step, step_out[:, sl]))
            if p.keep_probs:
                new_probs.append(jnp.where(commit[..., None], probs, probs_out[i]))
            else:
                new_probs.append(probs_out[i])
        masked = jnp.concatenate(new_masked, axis=1)
        evals = jnp.where(any_before, step + 1, evals)
        tokens = tokens.at[:, tgt_idx].set(new_tok_t)
        return (step + 1, tokens, masked, jnp.concatenate(new_conf, axis=1),
                jnp.concatenate(new_step, axis=1), tuple(new_probs), evals, key), record

    def write_trace(buf, record, step):
        if not tracing:
            return buf
        return jax.tree.map(lambda b, r: b.at[step].set(r.astype(b.dtype)), buf, record)

    def decode(params, tokens, key, cparams=None):
        tokens = tokens.astype(jnp.int32)
        b = tokens.shape[0]
        masked = tokens[:, tgt_idx] == space.mask_id
        probs0 = tuple(jnp.zeros((b, p.span.length, p.vocab[1] - p.vocab[0]) if p.keep_probs else (0,),
                                 jnp.float32) for p in plans)
        state = (jnp.int32(0), tokens, masked, jnp.zeros((b, n_tgt), jnp.float32),
                 jnp.full((b, n_tgt), -1, jnp.int32), probs0, jnp.zeros((b,), jnp.int32), key)
        # Step 0 is always a full forward (it also fills the cache); later steps may reuse the cache.
        if use_cache:
            hidden_t, cache = full_hidden_and_cache(params, tokens)
        else:
            hidden_t, cache = full_hidden(params, tokens), None
        state, record = commit_step(params, state, hidden_t, cparams)
        trace = ()
        if tracing:  # one record per step; zeros where a step did not run
            trace = jax.tree.map(lambda r: jnp.zeros((cap,) + r.shape, r.dtype), record)
            trace = write_trace(trace, record, 0)

        def cond(carry):
            st = carry[0]
            return (st[0] < cap) & jnp.any(st[2])

        def body(carry):
            # the cache is carried when steps write into it (in place) or a refresh may replace it;
            # otherwise it is a loop invariant closed over
            st, loop_cache, buf = carry
            if not use_cache:
                hidden_t = full_hidden(params, st[1])
            elif settings.refresh_blocks:
                cur, cache_block = loop_cache
                block = _action_block_of(plans, st[2])
                hidden_t, cur = jax.lax.cond(
                    jnp.any(block != cache_block), lambda c: full_hidden_and_cache(params, st[1]),
                    lambda c: cached_hidden(params, st[1], c), cur)
                loop_cache = (cur, block)
            elif in_place:
                hidden_t, loop_cache = cached_hidden(params, st[1], loop_cache)
            else:
                hidden_t, _ = cached_hidden(params, st[1], cache)
            new_st, rec = commit_step(params, st, hidden_t, cparams)
            return new_st, loop_cache, write_trace(buf, rec, st[0])

        if use_cache and settings.refresh_blocks:
            loop_cache = (cache, _action_block_of(plans, masked))
        else:
            loop_cache = cache if in_place else ()
        state, _, trace = jax.lax.while_loop(cond, body, (state, loop_cache, trace))
        step, tokens, masked, conf_out, step_out, probs_out, evals, _ = state
        spans = {}
        for i, p in enumerate(plans):
            sl = slice(p.offset, p.offset + p.span.length)
            spans[p.span.name] = SpanOutput(tokens[:, p.span.slice], conf_out[:, sl], step_out[:, sl],
                                            probs_out[i] if p.keep_probs else None)
        return DecodeResult(tokens, spans, evals, step, trace if tracing else None)

    return Decoder(jax.jit(decode, compiler_options=compiler_options), layout, settings, cap, uses_controller)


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
