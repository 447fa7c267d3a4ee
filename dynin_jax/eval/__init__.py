"""Evaluation: the mjx_libero rollout harness (`run_evaluation`). Image metrics (PSNR, SSIM) are
dynin_jax.tokenizers.vision.image_metrics."""

from dynin_jax.eval.config import Condition, EvalConfig, Unit
from dynin_jax.eval.runner import run_evaluation

__all__ = ["Condition", "EvalConfig", "Unit", "run_evaluation"]
