"""Stage-2 trajectory metadata text (paper §4.3.1, eq. trajectory_jerk; SPEC §4).

The PO metadata span holds `metadata_text(...)` encoded by the text tokenizer, after `<|meta|>`:

    "Action-Chunk Jerk: 123.4; Trajectory Steps: 200; Success: true"

jerk with one decimal, steps as an integer, success as `true` / `false`; fields in this order,
separated by "; ". Training uses the demonstration's values (success is always true there); rollouts
use ROLLOUT_DEFAULTS unless overridden.
"""

from __future__ import annotations

import math

import numpy as np

DT_LIBERO = 0.05  # 20 Hz (LIBERO, VLABench); the 15 Hz real-world setting uses 1/15
ARM_DIMS = 6  # the gripper channel (index 6) is excluded from the jerk
ROLLOUT_DEFAULTS = {"jerk": 300.0, "steps": 200, "success": True}


def chunk_jerk(u, dt: float = DT_LIBERO, *, delta: bool = True) -> float:
    """Mean third-difference norm of one normalized action chunk.

    u: float[H, 6], the first six normalized arm channels of an H-step chunk (H >= 4).
    The path is y_h = sum_{r <= h} u_r for delta actions, y_h = u_h for absolute actions;
    j_h = (y_h - 3 y_{h-1} + 3 y_{h-2} - y_{h-3}) / dt^3 for h = 3 .. H-1; returns mean_h ||j_h||_2
    (H = 5: (||j_3|| + ||j_4||) / 2).
    """
    u = np.asarray(u, np.float64)
    if u.ndim != 2 or u.shape[1] != ARM_DIMS:
        raise ValueError(f"chunk_jerk: u must be [H, {ARM_DIMS}] normalized arm channels (gripper "
                         f"excluded), got shape {u.shape}")
    if u.shape[0] < 4:
        raise ValueError(f"chunk_jerk: need H >= 4 steps for a third difference, got H={u.shape[0]}")
    if not np.all(np.isfinite(u)):
        raise ValueError("chunk_jerk: u holds NaN/inf")
    if not dt > 0:
        raise ValueError(f"chunk_jerk: dt={dt} must be > 0")
    y = np.cumsum(u, axis=0) if delta else u
    j = (y[3:] - 3 * y[2:-1] + 3 * y[1:-2] - y[:-3]) / dt**3
    return float(np.mean(np.linalg.norm(j, axis=1)))


def metadata_text(jerk: float, steps: int, success: bool) -> str:
    """'Action-Chunk Jerk: {jerk:.1f}; Trajectory Steps: {steps}; Success: {true|false}'."""
    if not math.isfinite(jerk) or jerk < 0:
        raise ValueError(f"metadata jerk={jerk} must be finite and >= 0")
    if isinstance(steps, bool) or int(steps) != steps or steps < 0:
        raise ValueError(f"metadata steps={steps} must be an integer >= 0")
    if not isinstance(success, (bool, np.bool_)):
        raise ValueError(f"metadata success={success!r} must be a bool")
    return f"Action-Chunk Jerk: {float(jerk):.1f}; Trajectory Steps: {int(steps)}; Success: {str(bool(success)).lower()}"


def rollout_metadata_text(**overrides) -> str:
    """metadata_text with ROLLOUT_DEFAULTS (jerk 300, steps 200, success true), fields overridable."""
    unknown = sorted(set(overrides) - set(ROLLOUT_DEFAULTS))
    if unknown:
        raise ValueError(f"rollout_metadata_text: unknown fields {unknown}; expected {sorted(ROLLOUT_DEFAULTS)}")
    return metadata_text(**{**ROLLOUT_DEFAULTS, **overrides})
