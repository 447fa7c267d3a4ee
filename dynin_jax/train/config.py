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

Every field is checked when the sections are built (types against the annotations in
`io.config.config_section`, ranges and names in each section's `__post_init__`), so a bad config fails
with a `ConfigError` naming the field before any work; files and devices are checked by `train/preflight.py`.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

from dynin_jax.io.config import ConfigError, check_choice, check_range, check_ranges, config_section, plain
from dynin_jax.io.names import did_you_mean
from dynin_jax.model.config import ATTENTION_IMPLS, DTYPES, PRESETS, ModelConfig
from dynin_jax.model.remat import check_policy_name
from dynin_jax.objectives.layouts import LayoutConfig, Objective
from dynin_jax.tokens import SPACE_NAMES, TokenSpace

RESUME_MODES = ("latest", "latest_valid")  # io/checkpoint.py RESUME_MODES (that module imports Orbax)


@dataclasses.dataclass(frozen=True)
class ModelSection:
    preset: str = "tiny"
    dtype: str = "float32"
    param_dtype: str = "float32"
    attention_impl: str = "xla"
    scan_layers: bool = True
    remat_policy: str = "none"
    overrides: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        check_choice("model.preset", self.preset, PRESETS)
        check_choice("model.dtype", self.dtype, tuple(DTYPES))
        check_choice("model.param_dtype", self.param_dtype, tuple(DTYPES))
        check_choice("model.attention_impl", self.attention_impl, ATTENTION_IMPLS)
        try:
            check_policy_name(self.remat_policy, field="model.remat_policy")
        except ValueError as e:
            raise ConfigError(str(e)) from None


@dataclasses.dataclass(frozen=True)
class TokensSection:
    space: str = "tiny"
    num_bins: int = 32

    def __post_init__(self):
        check_choice("tokens.space", self.space, SPACE_NAMES)
        check_range("tokens.num_bins", self.num_bins, ">= 1")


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
        check_ranges("objectives", self, {"po_goal_dropout": "[0, 1)", "requests_per_step": ">= 1",
                                          "bin_mae_beta": ">= 0", "mask_eps": "(0, 1)"})
        for group in ("exposure", "lambdas"):
            for k, v in getattr(self, group).items():
                try:
                    Objective.parse(k)
                except ValueError as e:
                    raise ConfigError(f"objectives.{group}: {e}") from None
                check_range(f"objectives.{group}[{k!r}]", v, ">= 0")
        if not sum(self.exposure.values()) > 0:
            raise ConfigError(f"objectives.exposure={dict(self.exposure)} must give some objective a ratio > 0")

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
        check_ranges("optim", self, {"peak_lr": "> 0", "total_steps": ">= 1", "warmup_steps": ">= 0",
                                     "end_lr_ratio": "[0, 1]", "b1": "[0, 1)", "b2": "[0, 1)", "eps": "> 0",
                                     "weight_decay": ">= 0", "grad_clip": "> 0", "accum_steps": ">= 1"})
        if self.warmup_steps > self.total_steps:
            raise ConfigError(f"optim.warmup_steps={self.warmup_steps} must be in [0, optim.total_steps="
                              f"{self.total_steps}]")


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
        check_choice("data.source", self.source, ("synthetic", "mcap"))
        check_choice("data.feed", self.feed, ("host", "device"))
        check_ranges("data", self, {"batch_size": ">= 1", "num_episodes": ">= 0", "image_size": ">= 1",
                                    "episode_steps": ">= 0", "patch": ">= 1", "action_horizon": ">= 1",
                                    "action_dim": ">= 1", "proprio_bins": ">= 0"})
        for f in ("text_tokenizer", "vision_tokenizer"):
            if not getattr(self, f):
                raise ConfigError(f"data.{f} is empty; expected {'byte' if f[0] == 't' else 'color_grid'} "
                                  "or a tokenizer path")
        if self.source == "synthetic" and self.num_episodes < 1:
            raise ConfigError(f"data.num_episodes={self.num_episodes} must be >= 1 for data.source='synthetic'")
        if (self.source == "synthetic" or self.num_episodes > 0) and self.episode_steps < 2:
            raise ConfigError(f"data.episode_steps={self.episode_steps} must be >= 2 for generated episodes "
                              f"(data.source={self.source!r}, data.num_episodes={self.num_episodes})")
        if self.source == "mcap" and not self.path:
            raise ConfigError("data.source='mcap' needs data.path (the shard root written by "
                              "python -m dynin_jax.data.convert --out)")
        if self.vision_tokenizer == "color_grid" and self.image_size % self.patch:
            raise ConfigError(f"data.image_size={self.image_size} is not a multiple of data.patch={self.patch} "
                              "(the colour-grid tokenizer's cell)")


@dataclasses.dataclass(frozen=True)
class MeshSection:
    data: int = -1
    fsdp: int = 1
    tensor: int = 1

    def __post_init__(self):
        sizes = {"data": self.data, "fsdp": self.fsdp, "tensor": self.tensor}
        for k, v in sizes.items():
            if v != -1 and v < 1:
                raise ConfigError(f"mesh.{k}={v} must be positive, or -1 (fill the remaining devices)")
        if sum(v == -1 for v in sizes.values()) > 1:
            raise ConfigError(f"mesh: at most one of data/fsdp/tensor may be -1, got {sizes}")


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

    def __post_init__(self):
        check_ranges("run", self, {"max_steps": ">= 1", "log_every": ">= 1", "save_every": ">= 1", "keep": ">= 1",
                                   "seed": ">= 0", "time_limit_s": ">= 0", "deadline_unix": ">= 0",
                                   "fit_steps_to_s": ">= 0"})
        if self.resume_from not in RESUME_MODES:  # the Checkpointer's own wording, raised before any work
            raise ConfigError(f"run.resume_from={self.resume_from!r} must be one of {list(RESUME_MODES)}"
                              f"{did_you_mean(self.resume_from, RESUME_MODES)}")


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
            raise ConfigError(f"layout.action_len={self.layout.action_len} is not data.action_horizon*"
                              f"data.action_dim={self.data.action_horizon}*{self.data.action_dim}")
        space = self.token_space()
        if not 1 <= self.tokens.num_bins <= space.action_size:
            raise ConfigError(f"tokens.num_bins={self.tokens.num_bins} must be in [1, "
                              f"action_size={space.action_size}] of token space {space.name!r}")
        if self.run.fit_steps_to_s > 0 and self.optim.warmup_steps < FIT_UPDATES[1]:
            raise ConfigError(f"run.fit_steps_to_s > 0 times updates {FIT_UPDATES[0]}..{FIT_UPDATES[1]} inside the "
                              f"warm-up: optim.warmup_steps={self.optim.warmup_steps} must be >= {FIT_UPDATES[1]}")
        bins, sensors = self.data.proprio_bins, self.layout.sensor_lens
        if bins and len(sensors) != 1:
            raise ConfigError(f"data.proprio_bins={bins} needs layout.sensor_lens=[p] (one window of the p proprio "
                              f"channels), got {list(sensors)}")
        if sensors and not bins:
            raise ConfigError(f"layout.sensor_lens={list(sensors)} but data.proprio_bins=0: the proprio window is "
                              "the only sensor source; set data.proprio_bins (e.g. 256)")
        if bins and (not space.num_sensor_types or bins > space.sensor_block_sizes[0]):
            raise ConfigError(f"data.proprio_bins={bins} must be in [1, {space.sensor_block_sizes[:1] or 0}] (sensor "
                              f"block 0 of token space {space.name!r})")
        try:
            self.model_config()  # the preset with model.overrides: sizes, cuDNN needs, ...
        except ValueError as e:
            raise ConfigError(f"model: {e}") from None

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
        raise ConfigError(f"unknown config sections {unknown}; expected {sorted(_SECTIONS)}"
                          f"{did_you_mean(unknown[0], _SECTIONS)}")
    if "layout" not in d:
        raise ConfigError("config section 'layout' is required (image_tokens, instruction_len, action_len)")
    return TrainConfig(**{name: config_section(name, cls, d.get(name, {}) or {}, "config")
                          for name, cls in _SECTIONS.items()})
