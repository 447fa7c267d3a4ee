"""Training objectives (SPEC §4): layouts, serialization, target-only masking, losses, schedules."""

from dynin_jax.objectives.layouts import LayoutConfig, LayoutSpec, Objective, Span, make_layout, make_layouts
from dynin_jax.objectives.losses import (
    bin_centers,
    expected_bin_mae,
    mdm_loss,
    mixture_loss,
    select_target,
    target_vocab_range,
)
from dynin_jax.objectives.masking import Corrupted, block_mask, corrupt, iid_mask, sample_rho
from dynin_jax.objectives.metadata import (
    DT_LIBERO,
    ROLLOUT_DEFAULTS,
    chunk_jerk,
    metadata_text,
    rollout_metadata_text,
)
from dynin_jax.objectives.schedule import ObjectiveSchedule
from dynin_jax.objectives.serialize import Serialized, collate, required_keys, serialize

__all__ = [
    "LayoutConfig", "LayoutSpec", "Objective", "Span", "make_layout", "make_layouts",
    "bin_centers", "expected_bin_mae", "mdm_loss", "mixture_loss", "select_target", "target_vocab_range",
    "Corrupted", "block_mask", "corrupt", "iid_mask", "sample_rho",
    "DT_LIBERO", "ROLLOUT_DEFAULTS", "chunk_jerk", "metadata_text", "rollout_metadata_text",
    "ObjectiveSchedule",
    "Serialized", "collate", "required_keys", "serialize",
]
