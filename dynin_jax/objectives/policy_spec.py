"""What a policy needs to know of the run that trained it, stored with the checkpoint (meta['policy_spec']): the
contract between the trainer, which writes it, and `inference.Policy`, which reads it.

    spec = PolicySpec.from_meta(meta)     # the stored spec, or one derived from an older checkpoint's config

The spec replaces reading the whole training config (and importing the trainer's config module) at
inference: layout sizes, active action bins, chunk shape, image size and the tokenizers by name.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

from dynin_jax.objectives.layouts import LayoutConfig


@dataclasses.dataclass(frozen=True)
class PolicySpec:
    """layout: the static spans; num_bins: active B_A; action_horizon x action_dim: the chunk;
    image_size: square frames in pixels; text_tokenizer / vision_tokenizer: names or paths as trained
    (data.text_tokenizer, data.vision_tokenizer); patch: the colour-grid tokenizer's patch."""

    layout: LayoutConfig
    num_bins: int
    action_horizon: int
    action_dim: int
    image_size: int
    text_tokenizer: str
    vision_tokenizer: str
    patch: int = 8

    def __post_init__(self):
        if not isinstance(self.layout, LayoutConfig):
            object.__setattr__(self, "layout", LayoutConfig(**dict(self.layout)))
        if self.layout.action_len != self.action_horizon * self.action_dim:
            raise ValueError(f"PolicySpec: layout.action_len={self.layout.action_len} is not action_horizon x "
                             f"action_dim = {self.action_horizon} x {self.action_dim}")

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["layout"]["sensor_lens"] = list(self.layout.sensor_lens)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "PolicySpec":
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - fields)
        missing = sorted(f.name for f in dataclasses.fields(cls)
                         if f.default is dataclasses.MISSING and f.name not in d)
        if unknown or missing:
            raise ValueError(f"PolicySpec dict: unknown keys {unknown}, missing keys {missing}")
        return cls(**{k: (LayoutConfig(**dict(v)) if k == "layout" else v) for k, v in d.items()})

    @classmethod
    def from_train_config(cls, config: Mapping[str, Any]) -> "PolicySpec":
        """From a training config as a nested dict (`TrainConfig.to_dict()`, meta['config'])."""
        data = config["data"]
        return cls(layout=LayoutConfig(**dict(config["layout"])), num_bins=int(config["tokens"]["num_bins"]),
                   action_horizon=int(data["action_horizon"]), action_dim=int(data["action_dim"]),
                   image_size=int(data["image_size"]), text_tokenizer=str(data["text_tokenizer"]),
                   vision_tokenizer=str(data["vision_tokenizer"]), patch=int(data.get("patch", 8)))

    @classmethod
    def from_meta(cls, meta: Mapping[str, Any]) -> "PolicySpec":
        """A checkpoint's stored spec, or (checkpoints written before the spec existed) its training config's."""
        if "policy_spec" in meta:
            return cls.from_dict(meta["policy_spec"])
        if "config" in meta:
            return cls.from_train_config(meta["config"])
        raise ValueError(f"checkpoint meta has neither 'policy_spec' nor 'config' (keys: {sorted(meta)})")

    @classmethod
    def of(cls, cfg) -> "PolicySpec":
        """A PolicySpec as it is, or the spec of a training config object (anything with `to_dict()` giving
        the config sections)."""
        return cfg if isinstance(cfg, cls) else cls.from_train_config(cfg.to_dict())
