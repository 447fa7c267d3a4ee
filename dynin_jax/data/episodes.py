"""The in-memory episode record every source (OXE shards, simulator demos, generated data) produces."""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class Episode:
    """One trajectory in the common 7-D end-effector interface.

    images: uint8[T+1, H, W, 3]  observation before each action plus the final frame.
    actions: float32[T, 7]       3 translation, 3 rotation, absolute gripper in [0, 1] (1 = open).
    instruction: str             the task's language instruction.
    source: str                  dataset / suite name (selects the action statistics).
    proprio: float32[T+1, p]     robot state at each frame, or None.
    """

    images: np.ndarray
    actions: np.ndarray
    instruction: str
    source: str = "unknown"
    proprio: np.ndarray | None = None

    def __post_init__(self):
        if self.images.dtype != np.uint8 or self.images.ndim != 4 or self.images.shape[-1] != 3:
            raise ValueError(f"Episode.images must be uint8[T+1, H, W, 3], got "
                             f"{self.images.dtype}{list(self.images.shape)}")
        if self.actions.ndim != 2:
            raise ValueError(f"Episode.actions must be [T, d], got shape {list(self.actions.shape)}")
        if self.images.shape[0] != self.actions.shape[0] + 1:
            raise ValueError(f"Episode has {self.images.shape[0]} images for {self.actions.shape[0]} "
                             "actions; expected T+1 images for T actions")
        if not np.all(np.isfinite(self.actions)):
            bad = np.argwhere(~np.isfinite(self.actions))[0].tolist()
            raise ValueError(f"Episode.actions contain NaN/inf at [step, dim]={bad} (source {self.source})")
        if self.proprio is not None and (self.proprio.ndim != 2 or self.proprio.shape[0] != self.images.shape[0]):
            raise ValueError(f"Episode.proprio must be [T+1, p] = [{self.images.shape[0]}, p], got "
                             f"{list(self.proprio.shape)} (source {self.source})")
        if not self.instruction.strip():
            raise ValueError(f"Episode.instruction is empty (source {self.source})")

    @property
    def num_steps(self) -> int:
        return int(self.actions.shape[0])
