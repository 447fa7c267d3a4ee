"""Decode layouts: the static span structure of an inference query, with one or more target spans.

A training `LayoutSpec` has exactly one target. Inference also needs the composite layout of joint
action / next-state denoising (paper eq. joint_inference), which this module defines:

    JOINT  <|po|> <|wm|> <|soi|> V_t <|eoi|> | BOS instr EOS pad.. | [<|meta|> metadata] | [sensors]
           | <|soact|> A* <|eoact|> | <|soi|> V_{t+1}* <|eoi|> | [<|soi|> V_goal <|eoi|>]

It keeps both trained objective markers (Policy first, then World Modeling), the Policy context in
the Policy order, and puts the next-state span right after the action span, as in the World
Modeling layout; the goal (goal-guided variant (e)) follows, as the Policy goal follows the action.

`build_query` assembles token ids for any decode layout from per-span arrays; for single-target
layouts it equals `objectives.serialize` with the targets replaced by [MASK] (tested).
"""

from __future__ import annotations

import dataclasses
from typing import Mapping, Sequence

import numpy as np

from dynin_jax.objectives import LayoutConfig, LayoutSpec, make_layout
from dynin_jax.objectives.layouts import Span, fixed_token_id
from dynin_jax.tokens import Modality, TokenSpace


@dataclasses.dataclass(frozen=True)
class DecodeLayout:
    """Contiguous spans covering [0, length); `targets` (in sequence order) start as [MASK]."""

    name: str
    spans: tuple[Span, ...]
    length: int
    targets: tuple[Span, ...]

    def __post_init__(self):
        pos = 0
        for s in self.spans:
            if s.start != pos:
                raise ValueError(f"DecodeLayout {self.name}: span {s.name!r} starts at {s.start}, expected {pos}")
            pos = s.stop
        if pos != self.length:
            raise ValueError(f"DecodeLayout {self.name}: spans end at {pos}, length is {self.length}")
        names = [s.name for s in self.spans]
        if len(set(names)) != len(names):
            raise ValueError(f"DecodeLayout {self.name}: duplicate span names in {names}")
        if tuple(s for s in self.spans if s.role == "target") != self.targets or not self.targets:
            raise ValueError(f"DecodeLayout {self.name}: `targets` must list every target span in order")

    @classmethod
    def from_spec(cls, spec: LayoutSpec, name: str | None = None) -> "DecodeLayout":
        return cls(name or spec.objective.value, spec.spans, spec.length, (spec.target,))

    def span(self, name: str) -> Span:
        for s in self.spans:
            if s.name == name:
                return s
        raise ValueError(f"layout {self.name} has no span {name!r}; spans: {', '.join(self.names)}")

    def has_span(self, name: str) -> bool:
        return any(s.name == name for s in self.spans)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.spans)

    def target_positions(self) -> np.ndarray:
        """int32[T] positions of all target spans, concatenated in sequence order."""
        return np.concatenate([np.arange(s.start, s.stop) for s in self.targets]).astype(np.int32)

    def active_positions(self, window: int = 0) -> np.ndarray:
        """Targets plus up to `window` positions on each side of every target span (sorted int32)."""
        if window < 0:
            raise ValueError(f"refresh window={window} must be >= 0")
        keep = np.zeros(self.length, bool)
        for s in self.targets:
            keep[max(s.start - window, 0):min(s.stop + window, self.length)] = True
        return np.flatnonzero(keep).astype(np.int32)

    def context_positions(self, window: int = 0) -> np.ndarray:
        """Complement of `active_positions(window)`: the rows a context cache holds."""
        keep = np.ones(self.length, bool)
        keep[self.active_positions(window)] = False
        return np.flatnonzero(keep).astype(np.int32)


def single_layout(objective: str, cfg: LayoutConfig, **overrides) -> DecodeLayout:
    """The training layout of one objective (with LayoutConfig fields overridden, e.g. po_goal=True)."""
    cfg = dataclasses.replace(cfg, **overrides) if overrides else cfg
    spec = make_layout(objective, cfg)
    suffix = "_goal" if objective == "po" and cfg.po_goal else ""
    return DecodeLayout.from_spec(spec, name=f"{spec.objective.value}{suffix}")


def joint_layout(cfg: LayoutConfig, *, goal: bool) -> DecodeLayout:
    """The composite Policy + World Modeling layout (module docstring); goal=True adds the goal span."""
    spans: list[Span] = []
    pos = 0

    def add(name, modality, length, role, token=None):
        nonlocal pos
        spans.append(Span(name, int(modality), pos, int(length), role, token))
        pos += int(length)

    def image(name, role):
        add(f"{name}_soi", Modality.TEXT, 1, "fixed", "soi")
        add(name, Modality.VISION, cfg.image_tokens, role)
        add(f"{name}_eoi", Modality.TEXT, 1, "fixed", "eoi")

    add("objective", Modality.TEXT, 1, "fixed", "po")
    add("objective_wm", Modality.TEXT, 1, "fixed", "wm")
    image("image", "context")
    add("instruction", Modality.TEXT, cfg.instruction_len, "context")
    if cfg.metadata_len:
        add("metadata_meta", Modality.TEXT, 1, "fixed", "meta")
        add("metadata", Modality.TEXT, cfg.metadata_len - 1, "context")
    for m, n in enumerate(cfg.sensor_lens):
        add(f"sensor{m}_sosen", Modality.TEXT, 1, "fixed", "sosen")
        add(f"sensor{m}", Modality.SENSOR + m, n, "context")
        add(f"sensor{m}_eosen", Modality.TEXT, 1, "fixed", "eosen")
    add("action_soact", Modality.TEXT, 1, "fixed", "soact")
    add("action", Modality.ACTION, cfg.action_len, "target")
    add("action_eoact", Modality.TEXT, 1, "fixed", "eoact")
    image("next_image", "target")
    if goal:
        image("goal_image", "context")
    spans_t = tuple(spans)
    return DecodeLayout("joint_goal" if goal else "joint", spans_t, pos,
                        tuple(s for s in spans_t if s.role == "target"))


# ---- query assembly ---------------------------------------------------------------------------
def instruction_span(ids_per_row: Sequence[Sequence[int]], length: int, space: TokenSpace) -> np.ndarray:
    """BOS + text ids + EOS, EOS-padded to `length` (as `objectives.serialize`): int32[N, length]."""
    out = np.full((len(ids_per_row), length), space.eos_id, np.int32)
    for i, ids in enumerate(ids_per_row):
        ids = [int(x) for x in ids]
        if not ids:
            raise ValueError(f"instruction {i} encodes to no tokens")
        if len(ids) + 2 > length:
            raise ValueError(f"instruction {i}: {len(ids)} tokens + BOS/EOS > instruction_len {length}")
        out[i, :len(ids) + 2] = [space.bos_id, *ids, space.eos_id]
    return out


def metadata_span(ids_per_row: Sequence[Sequence[int]], length: int, space: TokenSpace) -> np.ndarray:
    """Metadata text ids after <|meta|>, EOS-padded to `length` = metadata_len - 1: int32[N, length]."""
    out = np.full((len(ids_per_row), length), space.eos_id, np.int32)
    for i, ids in enumerate(ids_per_row):
        ids = [int(x) for x in ids]
        if not ids or len(ids) > length:
            raise ValueError(f"metadata {i}: {len(ids)} tokens; need 1 .. metadata_len - 1 = {length}")
        out[i, :len(ids)] = ids
    return out


def _block_of(span: Span, space: TokenSpace) -> tuple[int, int]:
    return space.range(span.modality)


def build_query(layout: DecodeLayout, parts: Mapping[str, np.ndarray], space: TokenSpace,
                batch: int) -> np.ndarray:
    """Token ids int32[batch, L]: fixed spans from their token, context spans from `parts[name]`
    (int[batch, span.length] or int[span.length], global ids inside the span's block), target spans
    from `parts[name]` when given (e.g. a partially filled target) else [MASK]."""
    out = np.empty((batch, layout.length), np.int32)
    for s in layout.spans:
        if s.role == "fixed":
            out[:, s.slice] = fixed_token_id(s.token, space)
            continue
        if s.name not in parts or parts[s.name] is None:
            if s.role == "target":
                out[:, s.slice] = space.mask_id
                continue
            context = [x.name for x in layout.spans if x.role == "context"]
            raise ValueError(f"{layout.name} query is missing span {s.name!r} (context spans: {context})")
        x = np.asarray(parts[s.name])
        if x.ndim == 1:
            x = np.broadcast_to(x, (batch, x.shape[0]))
        if x.shape != (batch, s.length):
            raise ValueError(f"{layout.name} query: span {s.name!r} has shape {x.shape}, expected "
                             f"({batch}, {s.length})")
        lo, hi = _block_of(s, space)
        bad = (x < lo) | (x >= hi)
        if s.role == "target":
            bad &= x != space.mask_id
        if bad.any():
            r, c = (int(i) for i in np.argwhere(bad)[0])
            raise ValueError(f"{layout.name} query: span {s.name!r} row {r} position {c} holds id {int(x[r, c])}, "
                             f"outside its block [{lo}, {hi})")
        out[:, s.slice] = x
    return out
