"""Sensor tokenizer (paper §3.2.2, eqs. sensor_normalization / sensor_binning; SPEC §3).

A window s^(m): [H_m, d_m] is resampled to the observation timestamps, normalized with the
per-channel bounds of its `SensorSpec`, binned into B_{S_m} bins and mapped into sensor block m
(time-major). The binning is the action tokenizer's (`action.uniform_tokenize`).
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any

import numpy as np

from dynin_jax.tokenizers.action import (_check_finite, check_bound_values, uniform_detokenize,
                                         uniform_tokenize)
from dynin_jax.tokens import TokenSpace


@dataclasses.dataclass(frozen=True)
class SensorSpec:
    """One typed sensor stream.

    Attributes:
      name: stream name (e.g. "force_torque").
      type_index: m, the sensor block of the token space (`space.sensor_starts[m]`).
      num_bins: active bins B_{S_m}, at most the block size.
      low, high: per-channel robust bounds (e.g. q01 / q99 of the training split), len d_m.
    """

    name: str
    type_index: int
    num_bins: int
    low: tuple[float, ...]
    high: tuple[float, ...]

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"SensorSpec.name must be a non-empty string, got {self.name!r}")
        for field in ("type_index", "num_bins"):
            v = getattr(self, field)
            if isinstance(v, bool) or int(v) != v:
                raise ValueError(f"SensorSpec.{field}={v!r} must be an integer")
            object.__setattr__(self, field, int(v))
        if self.type_index < 0:
            raise ValueError(f"SensorSpec.type_index={self.type_index} must be >= 0")
        if self.num_bins < 1:
            raise ValueError(f"SensorSpec.num_bins={self.num_bins} must be >= 1")
        low = tuple(float(x) for x in np.asarray(self.low, dtype=np.float64).reshape(-1))
        high = tuple(float(x) for x in np.asarray(self.high, dtype=np.float64).reshape(-1))
        if not low:
            raise ValueError(f"SensorSpec {self.name!r}: low must be non-empty")
        if len(high) != len(low):
            raise ValueError(f"SensorSpec {self.name!r}: len(high) {len(high)} != len(low) {len(low)}")
        check_bound_values(low, high, f"SensorSpec {self.name!r}: ")
        object.__setattr__(self, "low", low)
        object.__setattr__(self, "high", high)

    @property
    def dim(self) -> int:
        return len(self.low)

    def check_space(self, space: TokenSpace) -> None:
        """The spec's block must exist in `space` and hold num_bins ids."""
        if self.type_index >= space.num_sensor_types:
            raise ValueError(f"SensorSpec {self.name!r}: type_index={self.type_index} but the token space has "
                             f"{space.num_sensor_types} sensor blocks")
        size = space.sensor_block_sizes[self.type_index]
        if self.num_bins > size:
            raise ValueError(f"SensorSpec {self.name!r}: num_bins={self.num_bins} must be in "
                             f"[1, sensor_block_sizes[{self.type_index}]={size}]")

    @classmethod
    def from_data(cls, name: str, type_index: int, num_bins: int, values, q_low: float = 0.01,
                  q_high: float = 0.99) -> "SensorSpec":
        """Per-channel quantile bounds of values: float[N, d] (paper: q01 / q99 for force/torque)."""
        v = np.asarray(values, dtype=np.float64)
        if v.ndim != 2 or v.shape[0] == 0 or v.shape[1] == 0:
            raise ValueError(f"values must be [N, d] with N, d >= 1, got shape {v.shape}")
        _check_finite(v, "values")
        if not 0.0 <= q_low < q_high <= 1.0:
            raise ValueError(f"need 0 <= q_low < q_high <= 1, got q_low={q_low}, q_high={q_high}")
        return cls(name=name, type_index=type_index, num_bins=num_bins,
                   low=tuple(np.quantile(v, q_low, axis=0).tolist()),
                   high=tuple(np.quantile(v, q_high, axis=0).tolist()))

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "type_index": self.type_index, "num_bins": self.num_bins,
                "low": list(self.low), "high": list(self.high)}

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "SensorSpec":
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown, missing = sorted(set(d) - fields), sorted(fields - set(d))
        if unknown or missing:
            raise ValueError(f"SensorSpec dict: unknown keys {unknown}, missing keys {missing}")
        return cls(**d)

    @classmethod
    def from_json(cls, text: str) -> "SensorSpec":
        return cls.from_dict(json.loads(text))


def resample_to_timestamps(values, t_values, t_obs) -> np.ndarray:
    """Linear interpolation per channel, clamped to the first / last sample outside [t_0, t_end].

    values: float[T_s, d]; t_values: float[T_s] strictly increasing; t_obs: float[H] -> float[H, d].
    """
    v = np.asarray(values, dtype=np.float64)
    tv = np.asarray(t_values, dtype=np.float64)
    to = np.asarray(t_obs, dtype=np.float64)
    if v.ndim != 2 or v.shape[0] == 0:
        raise ValueError(f"values must be [T_s, d] with T_s >= 1, got shape {v.shape}")
    if tv.shape != (v.shape[0],):
        raise ValueError(f"t_values shape {tv.shape} != (T_s,) = ({v.shape[0]},) of values")
    if to.ndim != 1:
        raise ValueError(f"t_obs must be 1-D [H], got shape {to.shape}")
    _check_finite(v, "values")
    _check_finite(tv, "t_values")
    _check_finite(to, "t_obs")
    if tv.size > 1 and not (np.diff(tv) > 0).all():
        k = int(np.argmax(np.diff(tv) <= 0))
        raise ValueError(f"t_values must be strictly increasing: t_values[{k + 1}]={tv[k + 1]} <= "
                         f"t_values[{k}]={tv[k]}")
    return np.stack([np.interp(to, tv, v[:, j]) for j in range(v.shape[1])], axis=-1)


def tokenize_sensor(window, spec: SensorSpec, space: TokenSpace) -> np.ndarray:
    """window: float[H_m, d_m] (or [B, H_m, d_m]) -> int32[H_m*d_m]; ids = space.sensor_starts[m] + bin."""
    spec.check_space(space)
    m = spec.type_index
    return uniform_tokenize(window, spec.low, spec.high, spec.num_bins, space.sensor_starts[m],
                            space.sensor_block_sizes[m], field=f"sensor {spec.name!r} window",
                            block=f"sensor_block_sizes[{m}]")


def detokenize_sensor(tokens, spec: SensorSpec, space: TokenSpace, *, dim: int) -> np.ndarray:
    """tokens: int[H_m*d_m] (or [B, H_m*d_m]) -> float32[H_m, d_m] at the bin centres."""
    spec.check_space(space)
    m = spec.type_index
    return uniform_detokenize(tokens, spec.low, spec.high, spec.num_bins, space.sensor_starts[m],
                              space.sensor_block_sizes[m], dim=dim, field=f"sensor {spec.name!r} tokens",
                              dim_name="dim", block=f"sensor_block_sizes[{m}]")
