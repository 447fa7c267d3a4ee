"""Image quality metrics for tokenizer reconstructions, world-model frames and goal-state predictions.

PSNR and SSIM per image over [..., H, W, C] arrays (uint8 or float, `data_range` = 255 for uint8).
SSIM is Wang et al. 2004 as scikit-image computes it with `gaussian_weights=True, sigma=1.5,
use_sample_covariance=False` (an 11 x 11 Gaussian window, K1 = 0.01, K2 = 0.03, the map averaged
over window positions inside the image and over channels). `psnr`/`ssim` run in float64 numpy
(host-side evaluation); `psnr_jax`/`ssim_jax` are the same formulas in float32 jax.numpy for use
inside jitted code. tests/tokenizers/vision_image_metrics_test.py checks both against scikit-image.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

SIGMA, TRUNCATE, K1, K2 = 1.5, 3.5, 0.01, 0.03


def _check_pair(a, b, name: str):
    if a.shape != b.shape:
        raise ValueError(f"{name}: images have different shapes {list(a.shape)} and {list(b.shape)}")
    if a.ndim < 3:
        raise ValueError(f"{name}: images must be [..., H, W, C], got shape {list(a.shape)}")


def gaussian_window(sigma: float = SIGMA, truncate: float = TRUNCATE) -> np.ndarray:
    """float64[2r+1], r = int(truncate * sigma + 0.5), normalized (scipy.ndimage's kernel)."""
    r = int(truncate * sigma + 0.5)
    x = np.arange(-r, r + 1, dtype=np.float64)
    k = np.exp(-0.5 * (x / sigma) ** 2)
    return k / k.sum()


def _filter_valid(x, k, xp):
    """Separable 'valid' correlation over the H (-3) and W (-2) axes of x[..., H, W, C]."""
    n = len(k)
    h, w = x.shape[-3], x.shape[-2]
    y = sum(float(k[i]) * x[..., i:h - n + 1 + i, :, :] for i in range(n))
    return sum(float(k[i]) * y[..., :, i:w - n + 1 + i, :] for i in range(n))


def _ssim(a, b, data_range, xp, dtype):
    _check_pair(a, b, "ssim")
    k = gaussian_window()
    if a.shape[-3] < len(k) or a.shape[-2] < len(k):
        raise ValueError(f"ssim: images of {a.shape[-3]}x{a.shape[-2]} are smaller than the "
                         f"{len(k)}x{len(k)} window")
    x, y = xp.asarray(a).astype(dtype), xp.asarray(b).astype(dtype)
    c1, c2 = (K1 * data_range) ** 2, (K2 * data_range) ** 2
    mx, my = _filter_valid(x, k, xp), _filter_valid(y, k, xp)
    vx = _filter_valid(x * x, k, xp) - mx * mx
    vy = _filter_valid(y * y, k, xp) - my * my
    cxy = _filter_valid(x * y, k, xp) - mx * my
    s = ((2 * mx * my + c1) * (2 * cxy + c2)) / ((mx * mx + my * my + c1) * (vx + vy + c2))
    return s.mean(axis=(-3, -2, -1))


def _psnr(a, b, data_range, xp, dtype):
    _check_pair(a, b, "psnr")
    d = xp.asarray(a).astype(dtype) - xp.asarray(b).astype(dtype)
    mse = (d * d).mean(axis=(-3, -2, -1))
    with np.errstate(divide="ignore"):
        return 10.0 * xp.log10(data_range ** 2 / mse)  # identical images -> inf


def psnr(a, b, data_range: float = 255.0) -> np.ndarray:
    """PSNR in dB per image of [..., H, W, C] (inf where identical)."""
    return _psnr(np.asarray(a), np.asarray(b), float(data_range), np, np.float64)


def ssim(a, b, data_range: float = 255.0) -> np.ndarray:
    """Mean SSIM per image of [..., H, W, C]; H, W >= 11."""
    return _ssim(np.asarray(a), np.asarray(b), float(data_range), np, np.float64)


def psnr_jax(a, b, data_range: float = 255.0):
    return _psnr(a, b, float(data_range), jnp, jnp.float32)


def ssim_jax(a, b, data_range: float = 255.0):
    return _ssim(a, b, float(data_range), jnp, jnp.float32)
