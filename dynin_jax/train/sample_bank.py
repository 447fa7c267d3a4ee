"""Every example an `ExampleSampler` can draw, serialized once into its objective's static layout.

Small datasets (the LIBERO demos: a few million tokens once images are tokenized) fit in accelerator
memory as token rows, so a training batch becomes a gather of rows instead of host-side serialization:

    bank = SampleBank.build(sampler, layouts)
    bank.tokens["po"]          int32[N_po, L_po]   one row per (episode, chunk start t)
    bank.action_norm["po"]     float32[N_po, action_len]
    bank.row(objective, episode, t) -> row index;  bank.rows(objective, rng, n) -> the rows `n` draws of
    `sampler.draw` name, in the same order (the same numpy Generator calls as `ExampleSampler.sample`)

PO and WM have a row per (episode, t) with t = 0 .. T - H; GP and TU a row per episode. Rows are built by
writing each span's column block for all examples at once; `objectives.serialize` of the same example gives
the same tokens (tests/data/sample_bank_test.py).
"""

from __future__ import annotations

import dataclasses
from typing import Mapping

import numpy as np

from dynin_jax.data.samples import PROPRIO_SPAN, ExampleSampler, tu_frame_steps
from dynin_jax.objectives.layouts import LayoutSpec, Objective, fixed_token_id
from dynin_jax.tokenizers.action import normalize_with_stats, tokenize_with_stats
from dynin_jax.tokenizers.sensor import tokenize_sensor
from dynin_jax.tokens import TokenSpace

PER_START = ("po", "wm")  # objectives with one example per chunk start; the others have one per episode


def _instruction_rows(sampler: ExampleSampler, length: int, bos: bool) -> np.ndarray:
    """int32[E, length]: [BOS] + text + EOS, EOS-padded (serialize's text spans), one row per episode."""
    space = sampler.space
    out = np.full((len(sampler.episodes), length), space.eos_id, np.int32)
    for e, ep in enumerate(sampler.episodes):
        body = np.concatenate([[space.bos_id] if bos else [], ep.instruction, [space.eos_id]]).astype(np.int32)
        if ep.instruction.size + 2 > length + (0 if bos else 1):
            raise ValueError(f"episode {e}: instruction of {ep.instruction.size} tokens + BOS/EOS does not fit "
                             f"the {length + (0 if bos else 1)} positions of layout.instruction_len")
        out[e, :body.size] = body
    return out


@dataclasses.dataclass(frozen=True)
class SampleBank:
    """tokens / action_norm per objective name; starts[o]: int64[E + 1] first row of each episode."""

    tokens: Mapping[str, np.ndarray]
    action_norm: Mapping[str, np.ndarray]
    starts: Mapping[str, np.ndarray]
    sampler: ExampleSampler

    @classmethod
    def build(cls, sampler: ExampleSampler, layouts: Mapping[Objective, LayoutSpec]) -> "SampleBank":
        tokens, norms, starts = {}, {}, {}
        for obj, layout in layouts.items():
            o = Objective.parse(obj).value
            tokens[o], norms[o], starts[o] = _build_rows(sampler, layout)
        return cls(tokens, norms, starts, sampler)

    def row(self, objective: str, episode: int, t: int = 0) -> int:
        o = Objective.parse(objective).value
        return int(self.starts[o][episode]) + (int(t) if o in PER_START else 0)

    def rows(self, objective: str, rng: np.random.Generator, n: int) -> np.ndarray:
        """int32[n]: the rows of n consecutive `sampler.draw(objective, rng)` calls."""
        o = Objective.parse(objective).value
        return np.asarray([self.row(o, *self.sampler.draw(o, rng)) for _ in range(n)], np.int32)

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in self.tokens.values()) + sum(a.nbytes for a in self.action_norm.values())


def _build_rows(sampler: ExampleSampler, layout: LayoutSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    space: TokenSpace = sampler.space
    o = layout.objective.value
    eps = sampler.episodes
    counts = [sampler.num_starts(e) if o in PER_START else 1 for e in range(len(eps))]
    starts = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    n = int(starts[-1])
    episode = np.repeat(np.arange(len(eps)), counts)
    t = np.arange(n) - starts[episode]  # chunk start (0 for GP / TU)
    tokens = np.empty((n, layout.length), np.int32)
    action_len = layout.span("action").length if layout.has_span("action") else 0
    action_norm = np.zeros((n, action_len if o == "po" else 0), np.float32)

    def frames(step_of) -> np.ndarray:
        """int32[n, image_tokens]: the frame at step_of(episode index, its T, t) of each row."""
        return np.stack([eps[e].image_tokens[step_of(e, eps[e].actions.shape[0], int(tt))]
                         for e, tt in zip(episode, t)])

    chunk_tokens, chunk_norm = None, None
    if o in PER_START:  # every window of every episode, tokenized per step then cut into windows
        h = sampler.horizon
        tok, nrm = [], []
        for ep in eps:
            st = sampler._stats(ep.source)
            steps = tokenize_with_stats(ep.actions, st, sampler.num_bins, space).reshape(ep.actions.shape)
            norm = normalize_with_stats(ep.actions, st).astype(np.float32)
            win = np.lib.stride_tricks.sliding_window_view(steps, (h, steps.shape[1]))[:, 0]
            tok.append(win.reshape(win.shape[0], -1))
            win = np.lib.stride_tricks.sliding_window_view(norm, (h, norm.shape[1]))[:, 0]
            nrm.append(win.reshape(win.shape[0], -1))
        chunk_tokens, chunk_norm = np.concatenate(tok), np.concatenate(nrm)

    instr = None
    for span in layout.spans:
        sl = span.slice
        if span.role == "fixed":
            tokens[:, sl] = fixed_token_id(span.token, space)
        elif span.name == "instruction":
            if instr is None:
                instr = _instruction_rows(sampler, span.length, bos=span.role != "target")
            tokens[:, sl] = instr[episode]
        elif span.name == "image":
            tokens[:, sl] = frames(lambda e, T, tt: tt if o in PER_START else 0)
        elif span.name == "next_image":
            tokens[:, sl] = frames(lambda e, T, tt: tt + sampler.horizon)
        elif span.name == "goal_image":
            tokens[:, sl] = frames(lambda e, T, tt: -1)
        elif span.name.startswith("frame"):
            f = int(span.name[len("frame"):])
            tokens[:, sl] = frames(lambda e, T, tt: tu_frame_steps(T, sampler.tu_frames)[f])
        elif span.name == PROPRIO_SPAN and o == "po" and sampler.proprio is not None:
            tokens[:, sl] = np.stack([tokenize_sensor(eps[e].proprio[tt][None], sampler.proprio, space)
                                      for e, tt in zip(episode, t)])
        elif span.name == "action":
            tokens[:, sl] = chunk_tokens
            if o == "po":
                action_norm[:] = chunk_norm
        else:
            raise ValueError(f"SampleBank: layout {o} has span {span.name!r}, which the in-memory sampler does "
                             "not provide (sensor0 is the proprio window: data.proprio_bins > 0)")
    return tokens, action_norm, starts
