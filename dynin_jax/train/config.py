"""Typed training configuration. ml_collections stays at the CLI edge; `from_dict` turns it into these.

Field groups (documented in README "Configuration"):
  model       preset name, dtypes, attention kernel, layer scan, remat policy, size overrides
  tokens      token space name, active action bins B_A
  layout      static span sizes per objective (one jit per objective follows from them)
  objectives  exposure ratios, loss weights lambda, requests per micro-step, bin-MAE beta, masking eps
  optim       AdamW + warm-up/cosine, clipping, gradient accumulation
  data        source, tokenizers, chunking, per-request batch size
  mesh        device mesh sizes (data, fsdp, tensor); -1 fills the remaining devices
  run         steps, logging, checkpointing, seed, weights-only initialisation
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

from dynin_jax.config_variants import config_section, plain
from dynin_jax.model.config import ModelConfig
from dynin_jax.objectives.layouts import LayoutConfig, Objective
from dynin_jax.tokens import TokenSpace


@dataclasses.dataclass(frozen=True)
class ModelSection:
    preset: str = "tiny"
    dtype: str = "float32"
    param_dtype: str = "float32"
    attention_impl: str = "xla"
    scan_layers: bool = True
    remat_policy: str = "none"
    overrides: Mapping[str, Any] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass(frozen=True)
class TokensSection:
    space: str = "tiny"
    num_bins: int = 32


@dataclasses.dataclass(frozen=True)
class ObjectivesSection:
    exposure: Mapping[str, float] = dataclasses.field(
        default_factory=lambda: {"po": 0.65, "wm": 0.20, "tu": 0.05, "gp": 0.10})
    lambdas: Mapping[str, float] = dataclasses.field(
        default_factory=lambda: {"po": 1.0, "wm": 1.0, "tu": 1.0, "gp": 1.0})
    requests_per_step: int = 4
    bin_mae_beta: float = 0.2
    mask_eps: float = 1e-3
    # fraction of PO examples whose goal span (layout.po_goal) is hidden from attention, so one
    # checkpoint serves both action-only and goal-guided decoding (0 = always visible)
    po_goal_dropout: float = 0.0

    def __post_init__(self):
        if not 0.0 <= self.po_goal_dropout < 1.0:
            raise ValueError(f"objectives.po_goal_dropout={self.po_goal_dropout} must be in [0, 1)")
        for group in ("exposure", "lambdas"):
            for k, v in getattr(self, group).items():
                Objective.parse(k)
                if v < 0:
                    raise ValueError(f"objectives.{group}[{k!r}]={v} must be >= 0")
        if self.requests_per_step < 1:
            raise ValueError(f"objectives.requests_per_step={self.requests_per_step} must be >= 1")

    def lambda_of(self, obj: Objective) -> float:
        return float({Objective.parse(k): v for k, v in self.lambdas.items()}.get(obj, 1.0))


@dataclasses.dataclass(frozen=True)
class OptimSection:
    peak_lr: float = 2e-5
    warmup_steps: int = 4000
    total_steps: int = 21800        # optimizer updates of this segment (cosine horizon)
    end_lr_ratio: float = 0.1
    b1: float = 0.9
    b2: float = 0.95
    eps: float = 1e-8
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    accum_steps: int = 8
    offload_opt_state: bool = False  # keep Adam moments in pinned host memory between updates

    def __post_init__(self):
        if self.accum_steps < 1:
            raise ValueError(f"optim.accum_steps={self.accum_steps} must be >= 1")
        if self.total_steps < 1 or self.warmup_steps < 0 or self.warmup_steps > self.total_steps:
            raise ValueError(f"optim.warmup_steps={self.warmup_steps} must be in [0, optim.total_steps="
                             f"{self.total_steps}] and total_steps >= 1")


@dataclasses.dataclass(frozen=True)
class DataSection:
    source: str = "synthetic"       # "synthetic" (generated trajectories) | "mcap" (converted shards)
    path: str = ""
    num_episodes: int = 256
    image_size: int = 32
    episode_steps: int = 16
    text_tokenizer: str = "byte"    # "byte" | path to a local tokenizer.json
    vision_tokenizer: str = "color_grid"
    vision_token_cache: str = ""    # optional data/token_cache.py table of precomputed frame tokens
    patch: int = 8
    action_horizon: int = 5
    action_dim: int = 7
    batch_size: int = 8             # examples per objective request (global, over all devices)
    seed: int = 0
    # "host": batches serialized on the host per request; "device": every example serialized once and kept in
    # accelerator memory, batches gathered there (small datasets: train/device_feed.py)
    feed: str = "host"
    # > 0: PO shows the robot state at the chunk's first frame as sensor window 0 (layout.sensor_lens = [p]),
    # binned into this many bins with q01/q99 bounds of the training episodes (stored with the checkpoint)
    proprio_bins: int = 0

    def __post_init__(self):
        if self.source not in ("synthetic", "mcap"):
            raise ValueError(f"data.source={self.source!r}; expected 'synthetic' or 'mcap'")
        if self.feed not in ("host", "device"):
            raise ValueError(f"data.feed={self.feed!r}; expected 'host' or 'device'")
        if self.batch_size < 1:
            raise ValueError(f"data.batch_size={self.batch_size} must be >= 1")


@dataclasses.dataclass(frozen=True)
class MeshSection:
    data: int = -1
    fsdp: int = 1
    tensor: int = 1


@dataclasses.dataclass(frozen=True)
class RunSection:
    max_steps: int = 100            # optimizer updates to run in this invocation's segment
    log_every: int = 10
    save_every: int = 50
    keep: int = 3
    seed: int = 0
    init_weights_from: str = ""     # weights-only load (Stage-1 segment 2): fresh optimizer and schedule
    resume_from: str = "latest"     # or "latest_valid": the newest complete, verified checkpoint step
    time_limit_s: float = 0.0       # stop (after a save) once this invocation ran this long; 0 = no limit
    deadline_unix: float = 0.0      # stop (after a save) at this wall-clock time (time.time()); 0 = none
    # > 0: the run times its first updates (FIT_UPDATES after this invocation's start, inside the warm-up, where
    # the lr does not depend on the horizon) and then sets optim.total_steps = run.max_steps to the updates that
    # end training this many seconds after the invocation started, with run.save_every = a quarter of them (4
    # checkpoints); the checkpoints then store that fixed horizon, which a resumed run keeps
    fit_steps_to_s: float = 0.0
    tensorboard: bool = True
    progress: bool = True


FIT_UPDATES = (5, 25)  # updates timed by run.fit_steps_to_s (after the first ones, which compile)

_SECTIONS = {"model": ModelSection, "tokens": TokensSection, "layout": LayoutConfig,
             "objectives": ObjectivesSection, "optim": OptimSection, "data": DataSection,
             "mesh": MeshSection, "run": RunSection}


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    model: ModelSection
    tokens: TokensSection
    layout: LayoutConfig
    objectives: ObjectivesSection
    optim: OptimSection
    data: DataSection
    mesh: MeshSection
    run: RunSection

    def __post_init__(self):
        if self.layout.action_len != self.data.action_horizon * self.data.action_dim:
            raise ValueError(f"layout.action_len={self.layout.action_len} is not data.action_horizon*"
                             f"data.action_dim={self.data.action_horizon}*{self.data.action_dim}")
        space = self.token_space()
        if not 1 <= self.tokens.num_bins <= space.action_size:
            raise ValueError(f"tokens.num_bins={self.tokens.num_bins} must be in [1, "
                             f"action_size={space.action_size}] of token space {space.name!r}")
        if self.run.fit_steps_to_s < 0:
            raise ValueError(f"run.fit_steps_to_s={self.run.fit_steps_to_s} must be >= 0 (0 = fixed run.max_steps)")
        if self.run.fit_steps_to_s > 0 and self.optim.warmup_steps < FIT_UPDATES[1]:
            raise ValueError(f"run.fit_steps_to_s > 0 times updates {FIT_UPDATES[0]}..{FIT_UPDATES[1]} inside the "
                             f"warm-up: optim.warmup_steps={self.optim.warmup_steps} must be >= {FIT_UPDATES[1]}")
        bins, sensors = self.data.proprio_bins, self.layout.sensor_lens
        if bins < 0:
            raise ValueError(f"data.proprio_bins={bins} must be >= 0 (0 = no proprio window)")
        if bins and len(sensors) != 1:
            raise ValueError(f"data.proprio_bins={bins} needs layout.sensor_lens=[p] (one window of the p proprio "
                             f"channels), got {list(sensors)}")
        if sensors and not bins:
            raise ValueError(f"layout.sensor_lens={list(sensors)} but data.proprio_bins=0: the proprio window is "
                             "the only sensor source; set data.proprio_bins (e.g. 256)")
        if bins and (not space.num_sensor_types or bins > space.sensor_block_sizes[0]):
            raise ValueError(f"data.proprio_bins={bins} must be in [1, {space.sensor_block_sizes[:1] or 0}] (sensor "
                             f"block 0 of token space {space.name!r})")

    def token_space(self) -> TokenSpace:
        return TokenSpace.by_name(self.tokens.space)

    def model_config(self) -> ModelConfig:
        m = self.model
        return ModelConfig.preset(m.preset, self.token_space().total, dtype=m.dtype,
                                  param_dtype=m.param_dtype, attention_impl=m.attention_impl,
                                  scan_layers=m.scan_layers, remat_policy=m.remat_policy,
                                  **dict(m.overrides))

    def to_dict(self) -> dict[str, Any]:
        return {name: plain(dataclasses.asdict(getattr(self, name))) for name in _SECTIONS}


def from_dict(d: Mapping[str, Any]) -> TrainConfig:
    """Build a TrainConfig from a (nested) mapping, e.g. `ConfigDict.to_dict()`. Unknown keys fail."""
    d = dict(d)
    unknown = [k for k in d if k not in _SECTIONS]
    if unknown:
        raise ValueError(f"unknown config sections {unknown}; expected {sorted(_SECTIONS)}")
    if "layout" not in d:
        raise ValueError("config section 'layout' is required (image_tokens, instruction_len, action_len)")
    return TrainConfig(**{name: config_section(name, cls, d.get(name, {}) or {}, "config")
                          for name, cls in _SECTIONS.items()})
