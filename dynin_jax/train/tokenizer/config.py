"""Typed config of the LFQ tokenizer trainer (configs/tokenizer_mjx.py builds the dict).

Sections:
  model   `preset` "small" (MagvitConfig.small: downsample, ch, bits, num_res_blocks, num_groups) or
          "upstream"; `dtype`; `overrides` (any MagvitConfig field, applied last)
  tokens  token space name (its vision block must hold 2^bits codes)
  data    image source ("scenes" | "reach" | "frames"), image size, batch size, held-out set size, seed
  loss    L1/L2 reconstruction weights, LFQ commitment and entropy weights, entropy mode
  optim   AdamW with warm-up + cosine decay, global-norm clipping
  run     steps, wall-clock limit, logging/eval/checkpoint cadence, seed, progress bar
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

from dynin_jax.io.config import check_choice, check_ranges, config_section
from dynin_jax.tokenizers.vision.magvit_config import MagvitConfig
from dynin_jax.tokens import SPACE_NAMES, TokenSpace

KIND = "tokenizer"


@dataclasses.dataclass(frozen=True)
class ModelSection:
    preset: str = "small"
    downsample: int = 8
    ch: int = 64
    bits: int = 13
    num_res_blocks: int = 2
    num_groups: int = 32
    dtype: str = "float32"
    overrides: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    def magvit_config(self) -> MagvitConfig:
        if self.preset == "small":
            cfg = MagvitConfig.small(downsample=self.downsample, ch=self.ch, bits=self.bits,
                                     num_res_blocks=self.num_res_blocks, num_groups=self.num_groups,
                                     dtype=self.dtype)
        elif self.preset == "upstream":
            cfg = MagvitConfig.upstream(dtype=self.dtype)
        else:
            raise ValueError(f"model.preset={self.preset!r}; expected 'small' or 'upstream'")
        return MagvitConfig.from_dict({**cfg.to_dict(), **dict(self.overrides)})


@dataclasses.dataclass(frozen=True)
class TokensSection:
    space: str = "dynin_omni"

    def __post_init__(self):
        check_choice("tokens.space", self.space, SPACE_NAMES)


@dataclasses.dataclass(frozen=True)
class DataSection:
    source: str = "scenes"
    image_size: int = 128
    batch_size: int = 32
    heldout_size: int = 256
    seed: int = 0
    reach_episodes: int = 256  # "reach": frames of this many generated episodes
    frames_path: str = ""      # "frames": demo shard directory / .mcap / .npz of simulator renders
    heldout_every: int = 10    # "frames": every heldout_every-th episode is held out (never trained on)

    def __post_init__(self):
        for f in ("image_size", "batch_size", "heldout_size", "reach_episodes", "heldout_every"):
            if getattr(self, f) <= 0:
                raise ValueError(f"data.{f}={getattr(self, f)} must be > 0")
        if self.source == "frames" and not self.frames_path:
            raise ValueError("data.source='frames' needs data.frames_path (demo shard directory, .mcap or .npz)")


@dataclasses.dataclass(frozen=True)
class LossSection:
    l1: float = 1.0
    l2: float = 1.0
    commit: float = 0.02
    entropy: float = 0.1
    entropy_mode: str = "codebook"
    entropy_max_tokens: int = 4096
    entropy_temperature: float = 1.0

    def __post_init__(self):
        if self.entropy_mode not in ("bits", "codebook"):
            raise ValueError(f"loss.entropy_mode={self.entropy_mode!r}; expected 'bits' or 'codebook'")
        check_ranges("loss", self, {"l1": ">= 0", "l2": ">= 0", "commit": ">= 0", "entropy": ">= 0",
                                    "entropy_max_tokens": ">= 1", "entropy_temperature": "> 0"})
        if self.l1 == 0 and self.l2 == 0:
            raise ValueError("loss.l1 and loss.l2 are both 0: no reconstruction loss")


@dataclasses.dataclass(frozen=True)
class OptimSection:
    peak_lr: float = 3e-4
    warmup_steps: int = 200
    total_steps: int = 10000
    end_lr_ratio: float = 0.1
    b1: float = 0.9
    b2: float = 0.99
    eps: float = 1e-8
    weight_decay: float = 1e-4
    grad_clip: float = 1.0

    def __post_init__(self):
        check_ranges("optim", self, {"peak_lr": "> 0", "end_lr_ratio": "[0, 1]", "b1": "[0, 1)", "b2": "[0, 1)",
                                     "eps": "> 0", "weight_decay": ">= 0", "grad_clip": "> 0"})
        if self.total_steps < 1 or not 0 <= self.warmup_steps <= self.total_steps:
            raise ValueError(f"optim.warmup_steps={self.warmup_steps} must be in [0, optim.total_steps="
                             f"{self.total_steps}] and total_steps >= 1")


@dataclasses.dataclass(frozen=True)
class RunSection:
    max_steps: int = 10000
    time_limit_s: float = 0.0  # > 0: stop (then eval and save) after this much wall-clock time
    log_every: int = 50
    eval_every: int = 1000
    save_every: int = 1000
    keep: int = 2
    seed: int = 0
    eval_batch: int = 64
    progress: bool = True
    tensorboard: bool = True

    def __post_init__(self):
        for f in ("max_steps", "log_every", "eval_every", "save_every", "keep", "eval_batch"):
            if getattr(self, f) < 1:
                raise ValueError(f"run.{f}={getattr(self, f)} must be >= 1")
        check_ranges("run", self, {"time_limit_s": ">= 0", "seed": ">= 0"})


_SECTIONS = {"model": ModelSection, "tokens": TokensSection, "data": DataSection, "loss": LossSection,
             "optim": OptimSection, "run": RunSection}


@dataclasses.dataclass(frozen=True)
class TokenizerTrainConfig:
    model: ModelSection = ModelSection()
    tokens: TokensSection = TokensSection()
    data: DataSection = DataSection()
    loss: LossSection = LossSection()
    optim: OptimSection = OptimSection()
    run: RunSection = RunSection()

    def __post_init__(self):
        cfg = self.magvit_config()
        cfg.num_tokens(self.data.image_size, self.data.image_size)
        space = self.token_space()
        if space.vision_size < cfg.codebook_size:
            raise ValueError(f"model.bits={cfg.bits} gives {cfg.codebook_size} codes but tokens.space="
                             f"{self.tokens.space!r} has vision_size={space.vision_size}")

    def magvit_config(self) -> MagvitConfig:
        return self.model.magvit_config()

    def token_space(self) -> TokenSpace:
        return TokenSpace.by_name(self.tokens.space)

    def to_dict(self) -> dict[str, Any]:
        d = {name: dataclasses.asdict(getattr(self, name)) for name in _SECTIONS}
        d["model"]["overrides"] = dict(d["model"]["overrides"])
        return {"kind": KIND, **d}


def from_dict(d: Mapping[str, Any]) -> TokenizerTrainConfig:
    """From a nested mapping (e.g. `ConfigDict.to_dict()`); `kind` must be "tokenizer" if present."""
    d = dict(d)
    kind = d.pop("kind", KIND)
    if kind != KIND:
        raise ValueError(f"config kind={kind!r}; the tokenizer trainer expects {KIND!r}")
    unknown = [k for k in d if k not in _SECTIONS]
    if unknown:
        raise ValueError(f"unknown tokenizer config sections {unknown}; expected {sorted(_SECTIONS)}")
    return TokenizerTrainConfig(**{n: config_section(n, cls, d.get(n) or {}, "tokenizer config")
                                   for n, cls in _SECTIONS.items()})
