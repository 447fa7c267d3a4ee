"""Evaluation: image metrics (PSNR, SSIM); rollout runners, tables and videos land here too."""

from dynin_jax.eval.image_metrics import psnr, psnr_jax, ssim, ssim_jax

__all__ = ["psnr", "psnr_jax", "ssim", "ssim_jax"]
