"""Image noise of the `noise` family (numpy, uint8 [H, W, 3] -> uint8 [H, W, 3]): LIBERO-Plus's motion blur,
Gaussian blur, zoom blur, fog and glass blur, with their parameters per level (sub-level 2L of LIBERO-Plus's 1..10;
pixel magnitudes given at 256x256 and scaled with the image width)."""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

NOISE_KINDS = ("motion_blur", "gaussian_blur", "zoom_blur", "fog", "glass_blur")
NOISE_REF_SIZE = 256


def noise_params(kind: str, level: int, width: int = NOISE_REF_SIZE) -> dict:
    """Parameters of one noise kind at a level (LIBERO-Plus sub-level s = 2 * level of 1..10)."""
    s = 2 * level
    px = width / NOISE_REF_SIZE
    if kind == "motion_blur":
        return {"radius_px": (5 + 30 * (s - 1) / 9) * px, "sigma_px": (2 + 2 * (s - 1)) * px,
                "angle_deg": "uniform +-45 per env"}
    if kind == "gaussian_blur":
        return {"sigma_px": float(s) * px}
    if kind == "zoom_blur":
        return {"max_zoom": 1.10 + 0.44 * (s - 1) / 9}
    if kind == "fog":
        return {"strength": 0.5 + 0.5 * (s - 1)}
    if kind == "glass_blur":
        return {"sigma_px": (0.5 + 2.0 * (s - 1) / 9) * px, "shuffle_px": max(1, round((1 + 4 * (s - 1) / 9) * px)),
                "iterations": 2}
    raise ValueError(f"unknown noise kind {kind!r}; kinds: {NOISE_KINDS}")


def _to_float(img):
    return np.asarray(img, np.float32) / 255.0


def _to_uint8(x):
    return (np.clip(x, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def gaussian_blur(img, sigma):
    return _to_uint8(ndimage.gaussian_filter(_to_float(img), sigma=(sigma, sigma, 0), mode="reflect"))


def motion_kernel(radius, sigma, angle_deg):
    """One-sided line kernel (ImageMagick-style motion blur): Gaussian weights along a ray of length radius."""
    half = max(1, int(math.ceil(radius)))
    k = np.zeros((2 * half + 1, 2 * half + 1))
    t = np.linspace(0.0, radius, 4 * half + 1)
    w = np.exp(-t ** 2 / (2 * max(sigma, 1e-3) ** 2))
    th = math.radians(angle_deg)
    xs, ys = half + t * math.cos(th), half - t * math.sin(th)
    x0, y0 = np.floor(xs).astype(int), np.floor(ys).astype(int)
    fx, fy = xs - x0, ys - y0
    for dx, dy, ww in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        np.add.at(k, (np.clip(y0 + dy, 0, 2 * half), np.clip(x0 + dx, 0, 2 * half)), w * ww)
    return k / k.sum()


def motion_blur(img, radius, sigma, angle_deg):
    k = motion_kernel(radius, sigma, angle_deg)
    return _to_uint8(ndimage.convolve(_to_float(img), k[:, :, None], mode="nearest"))


def _interp_matrix(n, coords):
    """float32 [len(coords), n]: linear interpolation weights at fractional pixel coords (edges clamped)."""
    c = np.clip(coords, 0, n - 1)
    i0 = np.minimum(np.floor(c).astype(int), n - 2) if n > 1 else np.zeros(len(c), int)
    f = c - i0
    a = np.zeros((len(c), n), np.float32)
    rows = np.arange(len(c))
    a[rows, i0] += 1 - f
    if n > 1:
        a[rows, i0 + 1] += f
    return a


def zoom_blur(img, max_zoom, n=8):
    """Mean of the image and n centre zooms up to max_zoom (separable linear resampling)."""
    x = _to_float(img)
    h, w = x.shape[:2]
    acc = x.copy()
    for z in np.linspace(1.0, max_zoom, n + 1)[1:]:
        ay = _interp_matrix(h, (h - 1) / 2 + (np.arange(h) - (h - 1) / 2) / z)
        ax = _interp_matrix(w, (w - 1) / 2 + (np.arange(w) - (w - 1) / 2) / z)
        t = (ay @ x.reshape(h, -1)).reshape(x.shape)                  # rows resampled
        acc += (t.transpose(0, 2, 1) @ ax.T).transpose(0, 2, 1)        # then columns
    return _to_uint8(acc / (n + 1))


def fractal_noise(h, w, rng, octaves=5, decay=2.0):
    """float32 [h, w] in [0, 1]: sum of bilinearly upsampled random grids (a plasma-like fog field)."""
    f = np.zeros((h, w), np.float32)
    amp = 1.0
    for o in range(octaves):
        g = 2 ** (o + 1) + 1
        grid = rng.random((g, g)).astype(np.float32)
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        f += amp * ndimage.map_coordinates(grid, [yy * (g - 1) / max(h - 1, 1), xx * (g - 1) / max(w - 1, 1)],
                                           order=1)
        amp /= decay
    return (f - f.min()) / max(float(f.max() - f.min()), 1e-6)


def fog(img, strength, rng):
    x = _to_float(img)
    top = float(x.max())
    x = x + strength * fractal_noise(x.shape[0], x.shape[1], rng)[..., None]
    return _to_uint8(x * top / (top + strength))


def glass_blur(img, sigma, shuffle_px, rng, iterations=2):
    """Blur, locally scramble pixels (each takes a pixel up to shuffle_px away), blur again."""
    x = ndimage.gaussian_filter(_to_float(img), sigma=(sigma, sigma, 0), mode="reflect")
    h, w = x.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w]
    for _ in range(iterations):
        dy, dx = rng.integers(-shuffle_px, shuffle_px + 1, (2, h, w))
        x = x[np.clip(yy + dy, 0, h - 1), np.clip(xx + dx, 0, w - 1)]
    return _to_uint8(ndimage.gaussian_filter(x, sigma=(sigma, sigma, 0), mode="reflect"))


def apply_noise(img, kind: str, level: int, angle_deg: float, rng):
    """One agentview frame uint8 [H, W, 3] under noise `kind` at `level`."""
    prm = noise_params(kind, level, img.shape[1])
    if kind == "motion_blur":
        return motion_blur(img, prm["radius_px"], prm["sigma_px"], angle_deg)
    if kind == "gaussian_blur":
        return gaussian_blur(img, prm["sigma_px"])
    if kind == "zoom_blur":
        return zoom_blur(img, prm["max_zoom"])
    if kind == "fog":
        return fog(img, prm["strength"], rng)
    return glass_blur(img, prm["sigma_px"], prm["shuffle_px"], rng, prm["iterations"])
