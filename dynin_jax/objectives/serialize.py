"""Serialize one tokenized example into its objective's static layout (numpy, host side).

`example` holds global token ids already offset into their TokenSpace blocks:

    image        int[image_tokens]               vision ids (V_t for PO/WM, V_0 for GP)
    instruction  int[n], 1 <= n <= instruction_len - 2   text ids WITHOUT BOS/EOS
    actions      int[action_len]                 action ids, time-major (PO target, WM context)
    action_norm  float[action_len] in [-1, 1]     normalized action targets (PO, optional: bin-MAE)
    next_image   int[image_tokens]               WM target
    goal_image   int[image_tokens]               GP target; PO context when layout has po_goal
    frames       int[tu_frames, image_tokens]    TU context
    metadata     int[n], 1 <= n <= metadata_len - 1   text ids placed after <|meta|>, EOS-padded
    sensor{m}    int[sensor_lens[m]]             sensor-block ids of type m (PO with sensor spans)

Keys an objective does not use are ignored. Text spans are padded with EOS (LLaDA style) and every
position is attended (`attn_mask` all True); the mask field exists for batch-level padding.
"""

from __future__ import annotations

import dataclasses
from typing import Mapping, Sequence

import numpy as np

from dynin_jax.objectives.layouts import LayoutSpec, Objective, Span, fixed_token_id
from dynin_jax.tokens import Modality, TokenSpace


@dataclasses.dataclass(frozen=True)
class Serialized:
    """One example in layout order.

    tokens: int32[L]; modality: int32[L] (tokens.Modality ids); target_mask: bool[L];
    attn_mask: bool[L]; action_norm: float32[action_len] for PO examples that carry it, else None.
    """

    tokens: np.ndarray
    modality: np.ndarray
    target_mask: np.ndarray
    attn_mask: np.ndarray
    action_norm: np.ndarray | None = None


def required_keys(layout: LayoutSpec) -> tuple[str, ...]:
    """Example keys that `serialize` needs for this layout (action_norm is optional)."""
    keys = []
    for s in layout.spans:
        if s.role == "fixed":
            continue
        key = _source_key(s)
        if key not in keys:
            keys.append(key)
    return tuple(keys)


def _source_key(span: Span) -> str:
    if span.name.startswith("frame"):
        return "frames"
    if span.name == "action":
        return "actions"
    return span.name


def _ids(example: Mapping, key: str, objective: Objective) -> np.ndarray:
    x = np.asarray(example[key])
    if x.dtype == np.bool_ or not np.issubdtype(x.dtype, np.integer):
        raise ValueError(f"{objective.name} example: {key} must hold integer token ids, got dtype {x.dtype}")
    return x.astype(np.int64)


def _check_block(x: np.ndarray, lo: int, hi: int, field: str, block: str) -> None:
    bad = np.flatnonzero((x < lo) | (x >= hi))
    if bad.size:
        i = int(bad[0])
        raise ValueError(f"{field}: id {int(x.flat[i])} at position {i} is outside the {block} block "
                         f"[{lo}, {hi}) ({bad.size} bad ids)")


def _check_length(x: np.ndarray, n: int, field: str, unit: str = "tokens") -> None:
    if x.ndim != 1:
        raise ValueError(f"{field} must be 1-D, got shape {x.shape}")
    if x.shape[0] != n:
        raise ValueError(f"{field} has {x.shape[0]} {unit}, layout expects {n}")


def _check_plain_text(x: np.ndarray, field: str, space: TokenSpace) -> None:
    _check_block(x, 0, space.text_size, field, "text")
    reserved = {**space.special_ids, **{f"<|{k}|>": v for k, v in space.control_ids.items()}}
    for name, i in reserved.items():
        hits = np.flatnonzero(x == i)
        if hits.size:
            raise ValueError(f"{field}: position {int(hits[0])} holds the reserved id {i} ({name}); "
                             "pass plain text ids without BOS/EOS/control tokens")


def _padded_text(ids: np.ndarray, prefix: list[int], length: int, space: TokenSpace) -> np.ndarray:
    out = np.full((length,), space.eos_id, np.int64)
    body = np.concatenate([np.asarray(prefix, np.int64), ids, [space.eos_id]])
    out[: body.size] = body[:length]
    return out


def _span_tokens(span: Span, example: Mapping, layout: LayoutSpec, space: TokenSpace,
                 num_bins: int | None) -> np.ndarray:
    o, name = layout.objective, span.name
    if span.role == "fixed":
        return np.full((1,), fixed_token_id(span.token, space), np.int64)

    if name == "instruction":
        x = _ids(example, "instruction", o)
        if x.ndim != 1:
            raise ValueError(f"instruction must be 1-D text ids, got shape {x.shape}")
        if x.size == 0:
            raise ValueError("instruction is empty")
        total = span.length + (1 if span.role == "target" else 0)  # TU: BOS is its own span
        if x.size + 2 > total:
            raise ValueError(f"instruction: {x.size} tokens + BOS/EOS > instruction_len {total}")
        _check_plain_text(x, "instruction", space)
        prefix = [] if span.role == "target" else [space.bos_id]
        return _padded_text(x, prefix, span.length, space)

    if name == "metadata":
        x = _ids(example, "metadata", o)
        if x.ndim != 1:
            raise ValueError(f"metadata must be 1-D text ids, got shape {x.shape}")
        if x.size == 0:
            raise ValueError("metadata is empty")
        if x.size > span.length:
            raise ValueError(f"metadata: {x.size} tokens > metadata_len - 1 = {span.length} "
                             "(positions after <|meta|>)")
        _check_plain_text(x, "metadata", space)
        out = np.full((span.length,), space.eos_id, np.int64)
        out[: x.size] = x
        return out

    if name.startswith("frame"):
        frames = _ids(example, "frames", o)
        cfg_frames = sum(1 for s in layout.spans if s.name.startswith("frame") and s.role != "fixed")
        if frames.ndim != 2 or frames.shape != (cfg_frames, span.length):
            raise ValueError(f"frames has shape {frames.shape}, layout expects ({cfg_frames}, {span.length})")
        f = int(name[len("frame"):])
        x = frames[f]
        _check_block(x, *space.range(Modality.VISION), f"frames[{f}]", "vision")
        return x

    key = _source_key(span)
    x = _ids(example, key, o)
    _check_length(x, span.length, key)
    if span.modality >= Modality.SENSOR and span.modality - Modality.SENSOR >= space.num_sensor_types:
        raise ValueError(f"{key}: the layout has sensor type {span.modality - Modality.SENSOR} but the "
                         f"token space has {space.num_sensor_types} sensor blocks")
    if span.modality == Modality.ACTION and num_bins is not None:
        lo, hi = space.action_range(num_bins)
        _check_block(x, lo, hi, key, f"active action ({num_bins} bins)")
    else:
        block = {Modality.VISION: "vision", Modality.ACTION: "action"}.get(span.modality, key)
        _check_block(x, *space.range(span.modality), key, block)
    return x


def _action_norm(example: Mapping, n: int) -> np.ndarray | None:
    if "action_norm" not in example or example["action_norm"] is None:
        return None
    a = np.asarray(example["action_norm"])
    if not np.issubdtype(a.dtype, np.floating):
        raise ValueError(f"action_norm must be floating point, got dtype {a.dtype}")
    _check_length(a, n, "action_norm", "values")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"action_norm holds NaN/inf at positions {np.flatnonzero(~np.isfinite(a))[:8].tolist()}")
    if np.any(np.abs(a) > 1.0 + 1e-6):
        raise ValueError(f"action_norm must lie in [-1, 1]; max |value| is {float(np.abs(a).max()):.4g}")
    return a.astype(np.float32)


def serialize(objective: "Objective | str", example: Mapping[str, np.ndarray], layout: LayoutSpec,
              space: TokenSpace, *, num_bins: int | None = None) -> Serialized:
    """Place one example into `layout` (see the module docstring for `example`).

    num_bins: if given, action ids must lie in the first `num_bins` ids of the action block
    (the stage's active B_A); otherwise anywhere in the action block.
    """
    objective = Objective.parse(objective)
    if layout.objective is not objective:
        raise ValueError(f"serialize: objective {objective} but layout is for {layout.objective}")
    missing = [k for k in required_keys(layout) if k not in example]
    if missing:
        raise ValueError(f"{objective.name} example is missing {', '.join(map(repr, missing))} "
                         f"(needs {', '.join(required_keys(layout))})")
    parts = [_span_tokens(s, example, layout, space, num_bins) for s in layout.spans]
    tokens = np.concatenate(parts).astype(np.int32)
    modality = np.concatenate([np.full((s.length,), s.modality, np.int32) for s in layout.spans])
    target_mask = np.zeros((layout.length,), np.bool_)
    target_mask[layout.target_slice] = True
    action_norm = (_action_norm(example, layout.target.length) if objective is Objective.PO else None)
    return Serialized(tokens, modality, target_mask, np.ones((layout.length,), np.bool_), action_norm)


def collate(items: Sequence[Serialized], *, action_len: int | None = None) -> dict[str, np.ndarray]:
    """Stack same-layout items -> {tokens, modality, target_mask, attn_mask: [B, L],
    action_norm: float32[B, action_len] (zeros where absent), action_norm_valid: bool[B]}.

    action_len: width of action_norm; inferred from the items that carry one, else 0 unless given.
    """
    if not items:
        raise ValueError("collate: no items")
    first = items[0]
    for i, it in enumerate(items):
        if it.tokens.shape != first.tokens.shape:
            raise ValueError(f"collate: item {i} has length {it.tokens.shape[0]}, item 0 has "
                             f"{first.tokens.shape[0]} (one layout per batch)")
        if not np.array_equal(it.target_mask, first.target_mask):
            raise ValueError(f"collate: item {i} has a different target span than item 0 (one layout per batch)")
    widths = {it.action_norm.shape[0] for it in items if it.action_norm is not None}
    if action_len is not None:
        widths.add(int(action_len))
    if len(widths) > 1:
        raise ValueError(f"collate: action_norm widths differ: {sorted(widths)}")
    width = widths.pop() if widths else 0
    action_norm = np.zeros((len(items), width), np.float32)
    valid = np.zeros((len(items),), np.bool_)
    for i, it in enumerate(items):
        if it.action_norm is not None:
            action_norm[i] = it.action_norm
            valid[i] = True
    return {
        "tokens": np.stack([it.tokens for it in items]),
        "modality": np.stack([it.modality for it in items]),
        "target_mask": np.stack([it.target_mask for it in items]),
        "attn_mask": np.stack([it.attn_mask for it in items]),
        "action_norm": action_norm,
        "action_norm_valid": valid,
    }
