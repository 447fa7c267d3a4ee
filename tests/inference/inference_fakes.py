"""Fake backbones for decoding tests: 'hidden' is the full-vocabulary logit vector and the head slices it,
so a test decides exactly what the model predicts and can record what it was shown."""

import jax
import jax.numpy as jnp
import numpy as np

from dynin_jax import model as model_lib
from dynin_jax.inference import Backbone, build_query, single_layout
from dynin_jax.inference.layouts import instruction_span
from dynin_jax.objectives import LayoutConfig
from dynin_jax.tokens import Modality, TokenSpace

SPACE = TokenSpace.tiny()
NUM_BINS = 32
LAYOUT_CFG = LayoutConfig(image_tokens=16, instruction_len=12, action_len=35)
PO_GOAL = single_layout("po", LAYOUT_CFG, po_goal=True)   # targets in the middle: context on both sides


def po_goal_query(b: int, seed: int = 0) -> np.ndarray:
    """int32[b, L] PO-with-goal queries: random image and goal tokens, a 4-token instruction, masked actions."""
    rng = np.random.default_rng(seed)
    parts = {"image": rng.integers(*SPACE.range(Modality.VISION), (b, LAYOUT_CFG.image_tokens)),
             "goal_image": rng.integers(*SPACE.range(Modality.VISION), (b, LAYOUT_CFG.image_tokens)),
             "instruction": instruction_span([[72, 73, 74, 75]] * b, LAYOUT_CFG.instruction_len, SPACE)}
    return build_query(PO_GOAL, parts, SPACE, b)


def slicing_head(params, hidden, start, stop):
    return hidden[..., start:stop].astype(jnp.float32)


def pattern_logits(tokens, space=SPACE, num_bins=NUM_BINS, wm_bonus=None):
    """Full-vocab logits [B, L, V] that tempt every span out of its vocabulary.

    At sequence position p: text id 5 scores 20 (never a valid target), action bin num_bins + 3 scores
    10 (inside the action block but not active), action bin (3p) % B_A scores 5, bin (3p + 1) % B_A
    scores 4 and vision id (7p) % 256 scores 5 (times `wm_bonus(tokens)[:, None]` if given).
    """
    b, l = tokens.shape
    p = jnp.arange(l)
    v = space.total
    logits = jnp.zeros((b, l, v), jnp.float32)
    logits = logits.at[:, :, 5].set(20.0)
    a0 = space.action_start
    logits = logits.at[:, :, a0 + num_bins + 3].set(10.0)
    logits = logits.at[:, p, a0 + (3 * p) % num_bins].set(5.0)
    logits = logits.at[:, p, a0 + (3 * p + 1) % num_bins].set(4.0)
    vis = jnp.full((b,), 5.0) if wm_bonus is None else wm_bonus(tokens)
    logits = logits.at[:, p, space.vision_start + (7 * p) % 256].set(vis[:, None])
    return logits


def expected_action_bins(positions, num_bins=NUM_BINS):
    return (3 * np.asarray(positions)) % num_bins


def expected_vision_ids(positions, space=SPACE):
    return space.vision_start + (7 * np.asarray(positions)) % 256


class RecordingBackbone:
    """Backbone whose forward runs `logits_fn(tokens)` and appends every token batch it sees."""

    def __init__(self, logits_fn=pattern_logits):
        self.calls: list[np.ndarray] = []
        self.logits_fn = logits_fn

    def _record(self, tokens):
        self.calls.append(np.asarray(tokens))

    def forward(self, params, tokens):
        jax.debug.callback(self._record, tokens)
        return self.logits_fn(tokens)

    @property
    def backbone(self) -> Backbone:
        return Backbone(forward=self.forward, head=slicing_head)

    def calls_starting_with(self, token_id: int) -> list[np.ndarray]:
        return [c for c in self.calls if int(c[0, 0]) == token_id]


def model_reference_backbone(graphdef, *, two_part: bool = False) -> Backbone:
    """The plain model as a Backbone, a reference for `model_backbone`: no row padding, XLA attention.
    two_part: cached steps attend to the read-only cache and to their own keys in two softmax parts
    (`model.forward_with_context`; the cache comes back unchanged) instead of writing their K/V into it."""
    def forward_into_cache(p, t, pos, c):
        pos = np.asarray(pos)
        if two_part:
            return model_lib.forward_with_context(graphdef, p, t, c, positions=jnp.asarray(pos),
                                                  attention_impl="xla")[0], c
        return model_lib.forward_into_cache(graphdef, p, t, c, positions=jnp.asarray(pos), rows=pos,
                                            attention_impl="xla")

    return Backbone(forward=lambda p, t: model_lib.final_hidden(graphdef, p, t),
                    head=lambda p, h, lo, hi: model_lib.project_logits(p, h, lo, hi),
                    forward_kv=lambda p, t: model_lib.forward_with_kv(graphdef, p, t),
                    forward_into_cache=forward_into_cache)
