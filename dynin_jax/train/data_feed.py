"""From the configured data source to per-objective token batches.

`BatchFeed.batch(objective, micro_step, request)` is a pure function of the seed and its arguments,
so the data state of a run is just the micro-step counter (exact resume). Each process draws only
its own slice of the global batch.

data.source = "synthetic": generated reach episodes held in memory (`BatchFeed`).
data.source = "mcap": converted MCAP shards under data.path through the Grain pipeline
(`ShardBatchFeed`, dynin_jax/data/pipeline.py): per-objective balanced-rotation streams of this
process's data ranks; request k = micro_step * requests_per_step + request is batch
`index_o(k)` of its objective's stream, so the same pure-function contract holds. Optional
`data.path/pipeline.json` sets loader options (PIPELINE_DEFAULTS); with data.num_episodes > 0 and no
shards at data.path, a synthetic multi-source RLDS set is generated and converted there first.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os

import jax
import numpy as np

from dynin_jax.data.pipeline import ShardPipeline, build_pipeline
from dynin_jax.data.samples import ExampleSampler, compute_action_stats, proprio_spec, tokenize_episode
from dynin_jax.data.shard_episodes import load_tokenized_episodes
from dynin_jax.data.synthetic import generate_dataset
from dynin_jax.data.synthetic_oxe import ensure_synthetic_shards
from dynin_jax.data.token_cache import CachedEncoder
from dynin_jax.objectives import LayoutSpec, Objective, ObjectiveSchedule, collate, serialize
from dynin_jax.tokenizers.action import ActionStats
from dynin_jax.tokenizers.sensor import SensorSpec
from dynin_jax.tokenizers.text import load_text_tokenizer
from dynin_jax.tokenizers.vision import ColorGridTokenizer
from dynin_jax.tokenizers.vision.checkpoint_io import load_tokenizer
from dynin_jax.tokens import TokenSpace
from dynin_jax.train.config import TrainConfig
from dynin_jax.train.device_feed import DeviceFeed
from dynin_jax.train.sample_bank import SampleBank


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

    @property
    def sensor_specs(self) -> dict[str, SensorSpec]:
        return self.sampler.sensor_specs


def vision_encoder(cfg: TrainConfig, space: TokenSpace, cameras: int = 1):
    """(encode uint8[..., H, W, 3] -> global ids, tokens per image span) for data.vision_tokenizer:
    'color_grid' (parameter-free) or the path of a frozen LFQ / MAGViT-v2 tokenizer checkpoint."""
    d = cfg.data
    if d.vision_tokenizer == "color_grid":
        grid = ColorGridTokenizer(space, patch=d.patch)
        encode, per_image, what = grid.encode, grid.num_tokens(d.image_size, d.image_size), f"patch {d.patch}"
    else:
        if not os.path.exists(d.vision_tokenizer):
            raise FileNotFoundError(f"data.vision_tokenizer={d.vision_tokenizer!r}: no such tokenizer "
                                    "checkpoint (train one with configs/tokenizer_mjx.py or import "
                                    "MAGViT-v2 weights), or use 'color_grid'")
        encode, _, info = load_tokenizer(d.vision_tokenizer, space=space)
        per_image, what = info["num_tokens"](d.image_size, d.image_size), f"tokenizer {d.vision_tokenizer}"
    if d.vision_token_cache:  # frames tokenized once in large batches; misses fall back to `encode`
        encode = CachedEncoder(d.vision_token_cache, fallback=encode)
    n_img = per_image * cameras
    if n_img != cfg.layout.image_tokens:
        raise ValueError(f"layout.image_tokens={cfg.layout.image_tokens} but data.image_size="
                         f"{d.image_size} with {what} and {cameras} camera(s) gives {n_img} tokens")
    return encode, n_img


class GoalDropoutFeed:
    """Hides the PO goal span from attention (attn_mask False) in a fraction `rate` of PO examples, drawn
    from (seed, micro_step, request, process): the rest of the sequence then sees exactly what the
    goal-free PO layout shows (the goal span is its suffix), so one checkpoint serves both. Everything
    else is delegated to the wrapped feed."""

    def __init__(self, feed, layout: LayoutSpec, rate: float, seed: int):
        names = [s.name for s in layout.spans]
        if "goal_image" not in names:
            raise ValueError("objectives.po_goal_dropout > 0 needs layout.po_goal=True (a PO goal span)")
        first = names.index("goal_image_soi")
        if names[first:] != ["goal_image_soi", "goal_image", "goal_image_eoi"]:
            raise ValueError("objectives.po_goal_dropout needs the goal span last in the PO layout (no sensor "
                             f"spans after it); PO spans end with {names[first:]}")
        self.feed, self.rate, self.seed = feed, float(rate), int(seed)
        self.start = layout.spans[first].start

    def batch(self, objective: Objective, micro_step: int, request: int) -> dict[str, np.ndarray]:
        out = self.feed.batch(objective, micro_step, request)
        if Objective.parse(objective) != Objective.PO:
            return out
        rng = np.random.default_rng([self.seed, 0x60A1, micro_step, request, jax.process_index()])
        drop = rng.uniform(size=out["attn_mask"].shape[0]) < self.rate
        if drop.any():
            out = dict(out)
            out["attn_mask"] = out["attn_mask"].copy()
            out["attn_mask"][drop, self.start:] = False
        return out

    def __getattr__(self, name):
        return getattr(self.feed, name)


def build_feed(cfg: TrainConfig, layouts: dict[Objective, LayoutSpec], mesh=None):
    """The run's feed: host-serialized batches (data.feed='host'), or every example in accelerator memory
    (data.feed='device', `DeviceFeed`: needs the mesh)."""
    if cfg.data.feed == "device":
        if mesh is None:
            raise ValueError("data.feed='device' needs the trainer's mesh")
        bank = SampleBank.build(in_memory_sampler(cfg), layouts)
        return DeviceFeed(bank, layouts, mesh, global_batch=cfg.data.batch_size, seed=cfg.data.seed,
                          goal_dropout=cfg.objectives.po_goal_dropout if Objective.PO in layouts else 0.0)
    feed = _build_feed(cfg, layouts)
    rate = cfg.objectives.po_goal_dropout
    if rate > 0 and Objective.PO in layouts:
        feed = GoalDropoutFeed(feed, layouts[Objective.PO], rate, cfg.data.seed)
    return feed


def in_memory_sampler(cfg: TrainConfig) -> ExampleSampler:
    """Every episode of the configured source, tokenized, behind an ExampleSampler (synthetic episodes, or
    all episodes of the MCAP shards under data.path)."""
    space = cfg.token_space()
    d = cfg.data
    text = load_text_tokenizer(d.text_tokenizer, space)
    if d.source == "mcap":
        if not os.path.isdir(d.path):
            raise FileNotFoundError(f"data.path={d.path!r} does not exist (convert OXE with "
                                    "python -m dynin_jax.data.convert --out DIR)")
        opts = pipeline_options(d.path)
        encode_images, _ = vision_encoder(cfg, space, cameras=len(opts["cameras"]))
        tokenized, stats = load_tokenized_episodes(
            d.path, opts["mixture"], encode_images=encode_images, encode_text=text.encode, image_size=d.image_size,
            cameras=tuple(opts["cameras"]), max_instruction_tokens=cfg.layout.instruction_len - 2,
            threads=max(int(opts["threads"]), 1))
    else:
        episodes = generate_dataset(d.seed, d.num_episodes, image_size=d.image_size, num_steps=d.episode_steps)
        encode_images, _ = vision_encoder(cfg, space)
        tokenized = [tokenize_episode(ep, encode_images, text.encode) for ep in episodes]
        stats = compute_action_stats(episodes)
    proprio = None
    if d.proprio_bins:
        proprio = proprio_spec(tokenized, d.proprio_bins)
        if proprio.dim != cfg.layout.sensor_lens[0]:
            raise ValueError(f"layout.sensor_lens={list(cfg.layout.sensor_lens)} but the episodes carry {proprio.dim} "
                             f"proprio channels; set layout.sensor_lens=[{proprio.dim}]")
    return ExampleSampler(tokenized, stats, space, cfg.tokens.num_bins, d.action_horizon, cfg.layout.tu_frames,
                          proprio)


def _build_feed(cfg: TrainConfig, layouts: dict[Objective, LayoutSpec]) -> BatchFeed:
    if cfg.data.source == "mcap":
        if cfg.data.proprio_bins:
            raise ValueError("data.proprio_bins > 0 with data.source='mcap' needs data.feed='device' (the Grain "
                             "pipeline builds no proprio window)")
        return build_shard_feed(cfg, layouts)
    return BatchFeed(in_memory_sampler(cfg), layouts, cfg.token_space(), cfg.data.batch_size, cfg.data.seed)


# ---- MCAP shards through the Grain pipeline -------------------------------------------------------
REPO_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
# Loader options without a DataSection field yet (data.path/pipeline.json overrides them).
PIPELINE_DEFAULTS = {
    "mixture": os.path.join(REPO_ROOT, "data", "stage1_mixture.json"),  # file or {source: weight}
    "cameras": ["primary"],       # views concatenated into the image span
    "ranks_per_process": None,    # data ranks per process (None: local device count)
    "num_groups": 8, "num_records": None, "block": 1, "window": 4096,
    "threads": 0, "workers": 0, "prefetch": 2, "augment": False,
}


def pipeline_options(path: str) -> dict:
    opts = dict(PIPELINE_DEFAULTS)
    f = os.path.join(path, "pipeline.json")
    if os.path.exists(f):
        with open(f) as fh:
            user = json.load(fh)
        unknown = sorted(set(user) - set(opts))
        if unknown:
            raise ValueError(f"{f}: unknown keys {unknown}; expected {sorted(opts)}")
        opts.update(user)
    return opts


class _RequestMap:
    """Request k of the global stream -> (objective name, batch index of that objective)."""

    def __init__(self, schedule: ObjectiveSchedule):
        self.schedule = schedule

    def __call__(self, k: int) -> tuple[str, int]:
        n, r = divmod(int(k), self.schedule.requests_per_step)
        reqs = self.schedule.at(n)
        obj = reqs[r]
        return obj.value, self.schedule.counts(n)[obj] + sum(1 for o in reqs[:r] if o == obj)


def _serialize_batch(layouts, space, num_bins, objective: str, examples: list) -> dict:
    obj = Objective.parse(objective)
    layout = layouts[obj]
    items = [serialize(obj, ex, layout, space, num_bins=num_bins) for ex in examples]
    return collate(items, action_len=layout.span("action").length if layout.has_span("action") else None)


@dataclasses.dataclass
class ShardBatchFeed:
    """BatchFeed over MCAP shards: same `batch(objective, micro_step, request)` contract."""

    pipeline: ShardPipeline
    schedule: ObjectiveSchedule
    stats: dict[str, ActionStats]

    def batch(self, objective: Objective, micro_step: int, request: int) -> dict[str, np.ndarray]:
        expected = self.schedule.at(micro_step)[request]
        if Objective.parse(objective) != expected:
            raise ValueError(f"micro-step {micro_step} request {request} is {expected}, not {objective}")
        return self.pipeline.next_batch(micro_step * self.schedule.requests_per_step + request)

    def data_state(self, micro_step: int) -> dict:
        """Small JSON-able rotation position per objective and local rank (for checkpoint meta)."""
        k = micro_step * self.schedule.requests_per_step
        out = {"next_request": k}
        for obj in self.schedule.objectives:
            idx = self.schedule.counts(micro_step)[obj]
            out[obj.value] = {"batch_index": idx, **self.pipeline.data_state(obj.value, idx)}
        return out

    @property
    def action_stats(self) -> dict[str, ActionStats]:
        return self.stats


def build_shard_feed(cfg: TrainConfig, layouts: dict[Objective, LayoutSpec]) -> ShardBatchFeed:
    space = cfg.token_space()
    d = cfg.data
    if not d.path:
        raise ValueError("data.source='mcap' needs data.path (the shard root written by "
                         "python -m dynin_jax.data.convert --out)")
    if d.num_episodes > 0:  # tiny / smoke runs: generated RLDS -> MCAP through the real converter
        ensure_synthetic_shards(d.path, num_episodes=d.num_episodes, image_size=d.image_size,
                                num_steps=d.episode_steps, seed=d.seed)
    if not os.path.isdir(d.path):
        raise FileNotFoundError(f"data.path={d.path!r} does not exist (convert OXE with "
                                "python -m dynin_jax.data.convert --out DIR)")
    opts = pipeline_options(d.path)
    encode_images, _ = vision_encoder(cfg, space, cameras=len(opts["cameras"]))
    text = load_text_tokenizer(d.text_tokenizer, space)
    rpp = int(opts["ranks_per_process"] or jax.local_device_count())
    n_proc = jax.process_count()
    if d.batch_size % (n_proc * rpp):
        raise ValueError(f"data.batch_size={d.batch_size} must be divisible by processes x ranks_per_process "
                         f"= {n_proc} x {rpp}")
    schedule = ObjectiveSchedule(cfg.objectives.exposure, cfg.objectives.requests_per_step)
    p = jax.process_index()
    pipe = build_pipeline(
        d.path, opts["mixture"], encode_images=encode_images, encode_text=text.encode, space=space,
        num_bins=cfg.tokens.num_bins, horizon=d.action_horizon, tu_frames=cfg.layout.tu_frames,
        image_size=d.image_size, ranks=range(p * rpp, (p + 1) * rpp), num_ranks=n_proc * rpp,
        per_rank_batch=d.batch_size // (n_proc * rpp), seed=d.seed, request_fn=_RequestMap(schedule),
        finalize=functools.partial(_serialize_batch, layouts, space, cfg.tokens.num_bins),
        cameras=tuple(opts["cameras"]), max_instruction_tokens=cfg.layout.instruction_len - 2,
        augment=bool(opts["augment"]), goal_for_po=cfg.layout.po_goal, num_groups=int(opts["num_groups"]),
        num_records=opts["num_records"], block=int(opts["block"]), window=int(opts["window"]),
        threads=int(opts["threads"]), workers=int(opts["workers"]), prefetch=int(opts["prefetch"]))
    return ShardBatchFeed(pipe, schedule, dict(pipe.builder.stats))
