"""Evaluation: image metrics (PSNR, SSIM) and the mjx_libero rollout harness (`run_evaluation`)."""

from dynin_jax.eval.config import Condition, EvalConfig, Unit
from dynin_jax.eval.image_metrics import psnr, psnr_jax, ssim, ssim_jax
from dynin_jax.eval.runner import run_evaluation

__all__ = ["Condition", "EvalConfig", "Unit", "psnr", "psnr_jax", "run_evaluation", "ssim", "ssim_jax"]
