"""Decode settings: how each kind of target span is committed, and whether the context is reused.

`SpanSchedule` is the commitment rule of one span modality (base / threshold / cosine / controller, the
rules themselves in `schedules`); `DecodeSettings` holds one per modality and the context-reuse mode;
`ACTION_PRESETS` names the action schedules of the paper (base, BL1, BL7, BL35) and the learned controller.
"""

from __future__ import annotations

import dataclasses

from dynin_jax.inference import schedules
from dynin_jax.inference.layouts import DecodeLayout
from dynin_jax.io.names import did_you_mean
from dynin_jax.objectives.layouts import Span
from dynin_jax.tokens import Modality

SCHEDULE_KINDS = ("base", "threshold", "cosine", "controller")
CACHE_MODES = ("none", "prefix")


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
                             f"{did_you_mean(self.kind, SCHEDULE_KINDS, cutoff=0.6)}")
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
                             f"{did_you_mean(self.cache, CACHE_MODES, cutoff=0.6)}")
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
                             f"{did_you_mean(name, ACTION_PRESETS, cutoff=0.6)}")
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


def max_steps(layout: DecodeLayout, settings: DecodeSettings) -> int:
    """Step cap of the decode loop: the slowest span's worst case."""
    caps = []
    for s in layout.targets:
        sch = settings.schedule_for(s)
        caps.append(schedules.worst_case_steps(sch.kind, s.length, block_len=sch.block_len,
                                               tokens_per_step=sch.tokens_per_step, steps=sch.steps))
    return max(caps)
