"""Image codecs: JPEG through simplejpeg (libjpeg-turbo) when installed, Pillow otherwise; PNG through
Pillow. Decoding may downscale in the DCT domain (JPEG) before the exact resize, which is what makes
256 px training images cheap to get from larger frames.
"""

from __future__ import annotations

import io

import numpy as np

try:  # the fastest JPEG decoder on PyPI (reference oxe_data.md §5)
    import simplejpeg as _simplejpeg
except ImportError:  # pragma: no cover - exercised only where simplejpeg is absent
    _simplejpeg = None

JPEG_MAGIC = b"\xff\xd8\xff"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def backend() -> str:
    return "simplejpeg" if _simplejpeg is not None else "pillow"


def _pil():
    from PIL import Image
    return Image


def decode_image(data: bytes, min_size: tuple[int, int] | None = None) -> np.ndarray:
    """JPEG/PNG bytes -> uint8[H, W, 3] RGB. `min_size` (h, w) allows a JPEG DCT downscale that keeps
    at least that size (exact size is then set by `resize`)."""
    if data[:3] == JPEG_MAGIC and _simplejpeg is not None:
        if min_size is not None:
            return _simplejpeg.decode_jpeg(data, colorspace="RGB", min_height=min_size[0],
                                           min_width=min_size[1], min_factor=1)
        return _simplejpeg.decode_jpeg(data, colorspace="RGB")
    Image = _pil()
    img = Image.open(io.BytesIO(data))
    if img.format == "JPEG" and min_size is not None:
        img.draft("RGB", (min_size[1], min_size[0]))
    if img.mode != "RGB":
        if img.mode in ("I;16", "I;16B", "I"):
            raise ValueError(f"image is {img.mode} (depth?), expected an RGB camera frame")
        img = img.convert("RGB")
    return np.asarray(img, dtype=np.uint8)


def resize(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """uint8[H, W, 3] -> uint8[h, w, 3] (bilinear with antialiasing; identity when already that size)."""
    h, w = size
    if image.shape[:2] == (h, w):
        return image
    Image = _pil()
    return np.asarray(Image.fromarray(image).resize((w, h), Image.BILINEAR), dtype=np.uint8)


def encode_jpeg(image: np.ndarray, quality: int = 90) -> bytes:
    image = np.ascontiguousarray(image, dtype=np.uint8)
    if _simplejpeg is not None:
        return _simplejpeg.encode_jpeg(image, quality=quality, colorspace="RGB")
    buf = io.BytesIO()
    _pil().fromarray(image).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def encode_png(image: np.ndarray) -> bytes:
    buf = io.BytesIO()
    _pil().fromarray(np.ascontiguousarray(image, dtype=np.uint8)).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()
