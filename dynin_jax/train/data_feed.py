"""From the configured data source to per-objective token batches.

`BatchFeed.batch(objective, micro_step, request)` is a pure function of the seed and its arguments,
so the data state of a run is just the micro-step counter (exact resume). Each process draws only
its own slice of the global batch.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from dynin_jax.data.samples import ExampleSampler, compute_action_stats, tokenize_episode
from dynin_jax.data.synthetic import generate_dataset
from dynin_jax.objectives import LayoutSpec, Objective, collate, serialize
from dynin_jax.tokenizers.action import ActionStats
from dynin_jax.tokenizers.text import load_text_tokenizer
from dynin_jax.tokenizers.vision import ColorGridTokenizer
from dynin_jax.tokens import TokenSpace
from dynin_jax.train.config import TrainConfig


@dataclasses.dataclass
class BatchFeed:
    sampler: ExampleSampler
    layouts: dict[Objective, LayoutSpec]
    space: TokenSpace
    global_batch: int
    seed: int

    def __post_init__(self):
        n = jax.process_count()
        if self.global_batch % n:
            raise ValueError(f"data.batch_size={self.global_batch} is not divisible by the "
                             f"{n} processes")
        self.local_batch = self.global_batch // n

    def batch(self, objective: Objective, micro_step: int, request: int) -> dict[str, np.ndarray]:
        rng = np.random.default_rng([self.seed, micro_step, request, jax.process_index()])
        layout = self.layouts[objective]
        items = [serialize(objective, self.sampler.sample(objective.value, rng), layout, self.space,
                           num_bins=self.sampler.num_bins) for _ in range(self.local_batch)]
        return collate(items, action_len=layout.span("action").length if layout.has_span("action") else None)

    @property
    def action_stats(self) -> dict[str, ActionStats]:
        return self.sampler.stats


def build_feed(cfg: TrainConfig, layouts: dict[Objective, LayoutSpec]) -> BatchFeed:
    space = cfg.token_space()
    d = cfg.data
    if d.source == "mcap":
        raise NotImplementedError(
            f"data.source='mcap' (path {d.path!r}): the OXE/MCAP shard pipeline is not built yet "
            "(data issue); use data.source='synthetic' (e.g. configs/stage1_oxe.py:tiny)")
    if d.vision_tokenizer != "color_grid":
        raise NotImplementedError(
            f"data.vision_tokenizer={d.vision_tokenizer!r} is not available yet (vision tokenizer "
            "issue); use 'color_grid'")
    episodes = generate_dataset(d.seed, d.num_episodes, image_size=d.image_size,
                                num_steps=d.episode_steps)
    vision = ColorGridTokenizer(space, patch=d.patch)
    n_img = vision.num_tokens(d.image_size, d.image_size)
    if n_img != cfg.layout.image_tokens:
        raise ValueError(f"layout.image_tokens={cfg.layout.image_tokens} but data.image_size="
                         f"{d.image_size} with patch {d.patch} gives {n_img} tokens per image")
    text = load_text_tokenizer(d.text_tokenizer, space)
    tokenized = [tokenize_episode(ep, vision.encode, text.encode) for ep in episodes]
    sampler = ExampleSampler(tokenized, compute_action_stats(episodes), space, cfg.tokens.num_bins,
                             d.action_horizon, cfg.layout.tu_frames)
    return BatchFeed(sampler, layouts, space, d.batch_size, d.seed)
