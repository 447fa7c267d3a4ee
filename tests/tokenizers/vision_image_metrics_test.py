"""PSNR and SSIM against scikit-image (the maintained reference) and hand-computed cases."""

import numpy as np
import pytest

from dynin_jax.tokenizers.vision import image_metrics as im

skm = pytest.importorskip("skimage.metrics")


def _pair(seed, shape=(2, 24, 20, 3), noise=20.0):
    rng = np.random.default_rng(seed)
    a = rng.integers(0, 256, shape).astype(np.uint8)
    b = np.clip(a + rng.normal(0, noise, shape), 0, 255).astype(np.uint8)
    return a, b


def _sk_ssim(a, b, data_range=255):
    return skm.structural_similarity(a, b, data_range=data_range, channel_axis=-1, gaussian_weights=True,
                                     sigma=1.5, use_sample_covariance=False)


@pytest.mark.parametrize("noise", [3.0, 40.0])
def test_psnr_and_ssim_match_scikit_image(noise):
    a, b = _pair(0, noise=noise)
    want_p = [skm.peak_signal_noise_ratio(x, y, data_range=255) for x, y in zip(a, b)]
    want_s = [_sk_ssim(x, y) for x, y in zip(a, b)]
    np.testing.assert_allclose(im.psnr(a, b), want_p, rtol=1e-10)
    np.testing.assert_allclose(im.ssim(a, b), want_s, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(np.asarray(im.psnr_jax(a, b)), want_p, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(im.ssim_jax(a, b)), want_s, atol=2e-4)


def test_smooth_images_and_float_range():
    """Smooth content (where E[x^2] - E[x]^2 loses the most precision) and [0, 1] float images."""
    yy, xx = np.mgrid[0:32, 0:32] / 31.0
    a = np.stack([xx, yy, xx * yy], -1)
    b = np.clip(a + 0.02 * np.sin(9 * xx)[..., None], 0, 1)
    np.testing.assert_allclose(im.ssim(a, b, data_range=1.0), _sk_ssim(a, b, data_range=1.0), rtol=1e-9)
    np.testing.assert_allclose(float(im.ssim_jax(a, b, data_range=1.0)), _sk_ssim(a, b, 1.0), atol=2e-4)


def test_hand_computed_cases():
    a = np.zeros((1, 16, 16, 3), np.uint8)
    b = a.copy()
    b[..., 0] = 10  # mse = 100 / 3
    np.testing.assert_allclose(im.psnr(a, b), 10 * np.log10(255 ** 2 / (100 / 3)))
    assert np.isinf(im.psnr(a, a)).all() and np.allclose(im.ssim(a, a), 1.0)
    assert im.gaussian_window().shape == (11,) and np.isclose(im.gaussian_window().sum(), 1.0)


def test_errors():
    with pytest.raises(ValueError, match="different shapes"):
        im.psnr(np.zeros((2, 16, 16, 3)), np.zeros((2, 16, 16, 1)))
    with pytest.raises(ValueError, match="smaller than the 11x11 window"):
        im.ssim(np.zeros((8, 8, 3)), np.zeros((8, 8, 3)))
