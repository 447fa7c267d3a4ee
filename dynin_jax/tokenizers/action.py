"""Action tokenizer (paper §3.2.1, eq. action_binning; SPEC §3): fixed per-channel uniform binning.

    a_bar = clip(2 (a - l) / max(u - l, eps) - 1, -1, 1)
    b     = clip(floor(B (a_bar + 1) / 2), 0, B - 1)
    x     = v_start + b                                   (time-major: token h * d + j)
    a_hat = l + (2 (b + 1/2) / B - 1 + 1) / 2 * (u - l)   (bin centre)

The four elementwise helpers accept numpy or jax arrays (jax stays un-imported unless the caller
already uses it). Tokenize / detokenize validate concrete values and are numpy-only.
The same binning serves the sensor blocks (`sensor.py` calls `uniform_tokenize` / `uniform_detokenize`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
from typing import Any, Sequence

import numpy as np

from dynin_jax.tokens import TokenSpace

DEFAULT_EPS = 1e-8


def _xp(*xs):
    """jax.numpy if any input is a jax array, else numpy (never imports jax itself)."""
    jax = sys.modules.get("jax")
    if jax is not None and any(isinstance(x, jax.Array) for x in xs):
        import jax.numpy as jnp
        return jnp
    return np


def _as_float(xp, x):
    if xp is np:
        return np.asarray(x, dtype=np.float64)
    x = xp.asarray(x)
    return x if xp.issubdtype(x.dtype, xp.floating) else x.astype(xp.float32)


# ---- elementwise helpers (numpy or jnp) -------------------------------------------------------
def normalize_actions(actions, low, high, *, eps: float = DEFAULT_EPS):
    """clip(2 (a - l) / max(u - l, eps) - 1, -1, 1).  actions: float[..., d]; low, high: float[d]."""
    xp = _xp(actions, low, high)
    a, lo, hi = (_as_float(xp, v) for v in (actions, low, high))
    return xp.clip(2.0 * (a - lo) / xp.maximum(hi - lo, eps) - 1.0, -1.0, 1.0)


def actions_to_bins(actions_norm, num_bins: int):
    """clip(floor(B (a + 1) / 2), 0, B - 1) as int32.  actions_norm: float[...] in [-1, 1]."""
    xp = _xp(actions_norm)
    a = _as_float(xp, actions_norm)
    return xp.clip(xp.floor(num_bins * (a + 1.0) / 2.0), 0, num_bins - 1).astype(xp.int32)


def bins_to_normalized(bins, num_bins: int):
    """Bin centre 2 (b + 1/2) / B - 1.  bins: int[...] -> float[...]."""
    xp = _xp(bins)
    b = _as_float(xp, bins)
    return 2.0 * (b + 0.5) / num_bins - 1.0


def unnormalize_actions(a_norm, low, high):
    """l + (a + 1) / 2 (u - l).  a_norm: float[..., d]; low, high: float[d]."""
    xp = _xp(a_norm, low, high)
    a, lo, hi = (_as_float(xp, v) for v in (a_norm, low, high))
    return lo + (a + 1.0) / 2.0 * (hi - lo)


# ---- validation -------------------------------------------------------------------------------
def _check_finite(x: np.ndarray, field: str) -> None:
    bad = ~np.isfinite(x)
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        idx_s = str(idx[0]) if len(idx) == 1 else str(idx)
        kind = "NaN" if np.isnan(x[idx]) else "inf"
        raise ValueError(f"{field} contain {kind} at index {idx_s} ({int(bad.sum())} non-finite values)")


def _bounds(low, high, *, prefix: str = "") -> tuple[np.ndarray, np.ndarray]:
    lo = np.asarray(low, dtype=np.float64)
    hi = np.asarray(high, dtype=np.float64)
    if lo.ndim != 1 or lo.size == 0:
        raise ValueError(f"{prefix}low must be a non-empty 1-D sequence, got shape {lo.shape}")
    if hi.shape != lo.shape:
        raise ValueError(f"len({prefix}high) {hi.size} != len({prefix}low) {lo.size}")
    _check_finite(lo, f"{prefix}low")
    _check_finite(hi, f"{prefix}high")
    if (hi < lo).any():
        j = int(np.argmax(hi < lo))
        raise ValueError(f"{prefix}high[{j}]={hi[j]} < {prefix}low[{j}]={lo[j]}")
    return lo, hi


def check_bound_values(low: Sequence[float], high: Sequence[float], label: str) -> None:
    """Per-channel bounds of a stats record: finite, high >= low. `label` prefixes the messages
    ("ActionStats." -> "ActionStats.low[3]=nan is not finite")."""
    for name, vals in (("low", low), ("high", high)):
        for j, x in enumerate(vals):
            if not math.isfinite(x):
                raise ValueError(f"{label}{name}[{j}]={x} is not finite")
    for j, (lo, hi) in enumerate(zip(low, high)):
        if hi < lo:
            raise ValueError(f"{label}high[{j}]={hi} < low[{j}]={lo}")


def _dims(dims: Sequence[int], d: int, field: str) -> tuple[int, ...]:
    out = tuple(int(i) for i in dims)
    for i in out:
        if not 0 <= i < d:
            raise ValueError(f"{field} entry {i} is outside the channel range [0, {d})")
    if len(set(out)) != len(out):
        raise ValueError(f"{field}={out} has duplicate entries")
    return out


def _check_num_bins(num_bins: int, block_size: int, block: str) -> int:
    if isinstance(num_bins, bool) or int(num_bins) != num_bins:
        raise ValueError(f"num_bins={num_bins!r} must be an integer")
    if not 1 <= int(num_bins) <= block_size:
        raise ValueError(f"num_bins={num_bins} must be in [1, {block}={block_size}]")
    return int(num_bins)


# ---- generic block tokenizer (actions and sensors) ---------------------------------------------
def uniform_tokenize(values, low, high, num_bins: int, start: int, block_size: int, *,
                     zero_dims: Sequence[int] = (), eps: float = DEFAULT_EPS, field: str = "actions",
                     block: str = "action_size") -> np.ndarray:
    """values: float[H, d] or [B, H, d] -> int32[H*d] or [B, H*d], ids = start + bin, time-major."""
    num_bins = _check_num_bins(num_bins, block_size, block)
    lo, hi = _bounds(low, high)
    v = np.array(values, dtype=np.float64)  # copy: zero_dims are written in place
    if v.ndim not in (2, 3):
        raise ValueError(f"{field} must be [H, d] or [B, H, d], got shape {v.shape}")
    if v.shape[-1] != lo.size:
        raise ValueError(f"{field} last dim {v.shape[-1]} != len(low) {lo.size}")
    zd = _dims(zero_dims, lo.size, "zero_dims")
    if zd:
        v[..., list(zd)] = 0.0  # unused channels may hold NaN; they are dropped before the check
    _check_finite(v, field)
    bins = actions_to_bins(normalize_actions(v, lo, hi, eps=eps), num_bins)
    return (start + bins).reshape(*v.shape[:-2], v.shape[-2] * v.shape[-1]).astype(np.int32)


def uniform_detokenize(tokens, low, high, num_bins: int, start: int, block_size: int, *, dim: int,
                       zero_dims: Sequence[int] = (), field: str = "tokens", dim_name: str = "action_dim",
                       block: str = "action_size") -> np.ndarray:
    """tokens: int[H*d] or [B, H*d] -> float32[H, d] or [B, H, d] (bin centres, unnormalized)."""
    num_bins = _check_num_bins(num_bins, block_size, block)
    lo, hi = _bounds(low, high)
    if int(dim) != lo.size:
        raise ValueError(f"{dim_name}={dim} != len(low) {lo.size}")
    t = np.asarray(tokens)
    if t.ndim not in (1, 2):
        raise ValueError(f"{field} must be [L] or [B, L], got shape {t.shape}")
    if t.size and not np.issubdtype(t.dtype, np.integer):
        raise ValueError(f"{field} must be integer ids, got dtype {t.dtype}")
    if t.shape[-1] % dim:
        raise ValueError(f"{field} length {t.shape[-1]} is not divisible by {dim_name} {dim}")
    bad = (t < start) | (t >= start + num_bins)
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        idx_s = str(idx[0]) if len(idx) == 1 else str(idx)
        raise ValueError(f"{field} contain id {int(t[idx])} at index {idx_s}, outside the active bins "
                         f"[{start}, {start + num_bins}) (num_bins={num_bins})")
    zd = _dims(zero_dims, lo.size, "zero_dims")
    bins = (t.astype(np.int64) - start).reshape(*t.shape[:-1], t.shape[-1] // dim, dim)
    out = unnormalize_actions(bins_to_normalized(bins, num_bins), lo, hi)
    if zd:
        out[..., list(zd)] = 0.0
    return out.astype(np.float32)


# ---- actions ----------------------------------------------------------------------------------
def tokenize_actions(actions, low, high, num_bins: int, space: TokenSpace, *, zero_dims: Sequence[int] = (),
                     eps: float = DEFAULT_EPS) -> np.ndarray:
    """actions: float[H, d] or [B, H, d] -> int32[H*d] or [B, H*d]; id = space.action_start + bin.

    Token h * d + j holds channel j of step h. `zero_dims` are set to 0 before normalization.
    """
    return uniform_tokenize(actions, low, high, num_bins, space.action_start, space.action_size,
                            zero_dims=zero_dims, eps=eps, field="actions", block="action_size")


def detokenize_actions(tokens, low, high, num_bins: int, space: TokenSpace, *, action_dim: int,
                       zero_dims: Sequence[int] = ()) -> np.ndarray:
    """tokens: int[H*d] or [B, H*d] -> float32[H, d] or [B, H, d]; `zero_dims` are returned as 0."""
    return uniform_detokenize(tokens, low, high, num_bins, space.action_start, space.action_size,
                              dim=action_dim, zero_dims=zero_dims, field="tokens", dim_name="action_dim",
                              block="action_size")


@dataclasses.dataclass(frozen=True)
class ActionStats:
    """Per-channel robust bounds (q01/q99 of the motion channels), written with every checkpoint.

    Attributes:
      low, high: per-channel bounds, len d.
      gripper_dims: absolute channels in [0, 1]; their bounds are forced to (0, 1).
      zero_dims: constant / unused motion channels, set to 0 before tokenization and returned as 0.
    """

    low: tuple[float, ...]
    high: tuple[float, ...]
    gripper_dims: tuple[int, ...] = (6,)
    zero_dims: tuple[int, ...] = ()

    def __post_init__(self):
        low = [float(x) for x in np.asarray(self.low, dtype=np.float64).reshape(-1)]
        high = [float(x) for x in np.asarray(self.high, dtype=np.float64).reshape(-1)]
        if not low:
            raise ValueError("ActionStats.low must be non-empty")
        if len(high) != len(low):
            raise ValueError(f"ActionStats: len(high) {len(high)} != len(low) {len(low)}")
        gripper = _dims(self.gripper_dims, len(low), "ActionStats.gripper_dims")
        zero = _dims(self.zero_dims, len(low), "ActionStats.zero_dims")
        both = sorted(set(gripper) & set(zero))
        if both:
            raise ValueError(f"ActionStats: channels {both} are in both gripper_dims and zero_dims "
                             "(zero_dims are motion channels)")
        for j in gripper:
            low[j], high[j] = 0.0, 1.0
        check_bound_values(low, high, "ActionStats.")
        object.__setattr__(self, "low", tuple(low))
        object.__setattr__(self, "high", tuple(high))
        object.__setattr__(self, "gripper_dims", gripper)
        object.__setattr__(self, "zero_dims", zero)

    @property
    def dim(self) -> int:
        return len(self.low)

    @classmethod
    def from_data(cls, actions, q_low: float = 0.01, q_high: float = 0.99,
                  gripper_dims: Sequence[int] = (6,), const_tol: float = 1e-8) -> "ActionStats":
        """Per-channel quantiles of actions: float[N, d]. Non-gripper channels whose max - min <=
        const_tol become zero_dims."""
        a = np.asarray(actions, dtype=np.float64)
        if a.ndim != 2 or a.shape[0] == 0 or a.shape[1] == 0:
            raise ValueError(f"actions must be [N, d] with N, d >= 1, got shape {a.shape}")
        _check_finite(a, "actions")
        if not 0.0 <= q_low < q_high <= 1.0:
            raise ValueError(f"need 0 <= q_low < q_high <= 1, got q_low={q_low}, q_high={q_high}")
        gripper = _dims(gripper_dims, a.shape[1], "gripper_dims")
        low = np.quantile(a, q_low, axis=0)
        high = np.quantile(a, q_high, axis=0)
        const = np.ptp(a, axis=0) <= const_tol
        zero = tuple(j for j in range(a.shape[1]) if const[j] and j not in gripper)
        return cls(low=tuple(low.tolist()), high=tuple(high.tolist()), gripper_dims=gripper, zero_dims=zero)

    def to_dict(self) -> dict[str, Any]:
        return {"low": list(self.low), "high": list(self.high), "gripper_dims": list(self.gripper_dims),
                "zero_dims": list(self.zero_dims)}

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ActionStats":
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - fields)
        missing = sorted({"low", "high"} - set(d))
        if unknown or missing:
            raise ValueError(f"ActionStats dict: unknown keys {unknown}, missing keys {missing}")
        return cls(**{k: tuple(v) for k, v in d.items()})

    @classmethod
    def from_json(cls, text: str) -> "ActionStats":
        return cls.from_dict(json.loads(text))


def tokenize_with_stats(actions, stats: ActionStats, num_bins: int, space: TokenSpace) -> np.ndarray:
    """tokenize_actions with the bounds and zero dims of `stats` (gripper bounds already (0, 1))."""
    return tokenize_actions(actions, stats.low, stats.high, num_bins, space, zero_dims=stats.zero_dims)


def normalize_with_stats(actions, stats: ActionStats) -> np.ndarray:
    """The normalized actions that `tokenize_with_stats` bins (zero dims set to 0 first): float[..., d].

    These are the continuous targets of the expected-bin MAE auxiliary (paper eq. stage1_loss)."""
    a = np.array(actions, dtype=np.float64)
    if a.shape[-1] != stats.dim:
        raise ValueError(f"actions last dim {a.shape[-1]} != len(low) {stats.dim}")
    if stats.zero_dims:
        a[..., list(stats.zero_dims)] = 0.0
    _check_finite(a, "actions")
    return normalize_actions(a, np.asarray(stats.low), np.asarray(stats.high))


def detokenize_with_stats(tokens, stats: ActionStats, num_bins: int, space: TokenSpace) -> np.ndarray:
    """detokenize_actions with the bounds and zero dims of `stats`; action_dim = stats.dim."""
    return detokenize_actions(tokens, stats.low, stats.high, num_bins, space, action_dim=stats.dim,
                              zero_dims=stats.zero_dims)
