"""Evaluation: the mjx_libero rollout harness (`run_evaluation`). Image metrics (PSNR, SSIM) are
dynin_jax.tokenizers.vision.image_metrics."""

from dynin_jax.eval.config import Condition, EvalConfig, Unit


def run_evaluation(cfg, **kw):
    """See dynin_jax.eval.runner.run_evaluation (imported lazily: it pulls in the env stack)."""
    from dynin_jax.eval.runner import run_evaluation as _run
    return _run(cfg, **kw)


__all__ = ["Condition", "EvalConfig", "Unit", "run_evaluation"]
