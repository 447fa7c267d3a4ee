"""A deterministic, parameter-free image tokenizer for the tiny space and CPU runs.

Each `patch x patch` cell is replaced by its mean colour quantised to 3 bits red, 3 bits green and
2 bits blue (256 codes, MSB-first: code = r << 5 | g << 2 | b). Tokens are in raster order (row-major),
offset into the vision block of the TokenSpace, like the MAGViT-v2 tokenizer. Decoding paints each
cell with its bin-centre colour. It stands in for a learned tokenizer until one is trained: it keeps
the geometry of simple renders (positions of coloured objects) exactly, which is what tiny runs need.
"""

from __future__ import annotations

import numpy as np

from dynin_jax.tokens import TokenSpace

_BITS = (3, 3, 2)
NUM_CODES = 1 << sum(_BITS)


class ColorGridTokenizer:
    """images uint8[..., H, W, 3] <-> token ids int32[..., (H/patch)*(W/patch)]."""

    def __init__(self, space: TokenSpace, patch: int = 8):
        if space.vision_size < NUM_CODES:
            raise ValueError(f"ColorGridTokenizer needs vision_size >= {NUM_CODES}, "
                             f"token space has {space.vision_size}")
        if patch < 1:
            raise ValueError(f"patch={patch} must be >= 1")
        self.space, self.patch = space, patch

    def num_tokens(self, height: int, width: int) -> int:
        self._check_hw(height, width)
        return (height // self.patch) * (width // self.patch)

    def _check_hw(self, h, w):
        if h % self.patch or w % self.patch:
            raise ValueError(f"image size {h}x{w} is not a multiple of patch={self.patch}")

    def encode(self, images: np.ndarray) -> np.ndarray:
        images = np.asarray(images)
        if images.dtype != np.uint8 or images.ndim < 3 or images.shape[-1] != 3:
            raise ValueError(f"images must be uint8[..., H, W, 3], got {images.dtype}{list(images.shape)}")
        *lead, h, w, _ = images.shape
        self._check_hw(h, w)
        p = self.patch
        cells = images.reshape(*lead, h // p, p, w // p, p, 3).astype(np.float32).mean(axis=(-4, -2))
        code = np.zeros(cells.shape[:-1], np.int64)
        for c, bits in enumerate(_BITS):
            q = np.clip(np.floor(cells[..., c] / 256.0 * (1 << bits)), 0, (1 << bits) - 1).astype(np.int64)
            code = (code << bits) | q
        return (code.reshape(*lead, -1) + self.space.vision_start).astype(np.int32)

    def decode(self, tokens: np.ndarray, height: int, width: int) -> np.ndarray:
        tokens = np.asarray(tokens)
        n = self.num_tokens(height, width)
        if tokens.shape[-1] != n:
            raise ValueError(f"tokens last dim {tokens.shape[-1]} != {n} for a {height}x{width} image")
        code = tokens.astype(np.int64) - self.space.vision_start
        if code.min(initial=0) < 0 or code.max(initial=0) >= NUM_CODES:
            raise ValueError(f"vision token ids outside [{self.space.vision_start}, "
                             f"{self.space.vision_start + NUM_CODES})")
        chans = []
        shift = sum(_BITS)
        for bits in _BITS:
            shift -= bits
            q = (code >> shift) & ((1 << bits) - 1)
            chans.append((q + 0.5) * 256.0 / (1 << bits))
        rgb = np.stack(chans, -1).round().clip(0, 255).astype(np.uint8)
        p = self.patch
        rgb = rgb.reshape(*tokens.shape[:-1], height // p, width // p, 3)
        return rgb.repeat(p, axis=-3).repeat(p, axis=-2)
