"""Colour-grid tokenizer: hand-computed codes, round trip on flat cells, errors."""

import numpy as np
import pytest

from dynin_jax.tokenizers.vision import ColorGridTokenizer
from dynin_jax.tokens import TokenSpace


def test_hand_computed_codes_and_raster_order():
    space = TokenSpace.tiny()
    tok = ColorGridTokenizer(space, patch=2)
    img = np.zeros((2, 4, 3), np.uint8)
    img[:, :2] = (255, 0, 0)      # red cell: r=7, g=0, b=0 -> 7<<5 = 224
    img[:, 2:] = (0, 100, 200)    # g=floor(100/32)=3, b=floor(200/64)=3 -> 3<<2 | 3 = 15
    ids = tok.encode(img)
    assert ids.tolist() == [space.vision_start + 224, space.vision_start + 15]


def test_round_trip_on_bin_centres_and_batch_shape():
    space = TokenSpace.tiny()
    tok = ColorGridTokenizer(space, patch=4)
    rng = np.random.default_rng(0)
    codes = rng.integers(0, 256, size=(3, 4)) + space.vision_start
    img = tok.decode(codes, 8, 8)
    assert img.shape == (3, 8, 8, 3) and img.dtype == np.uint8
    np.testing.assert_array_equal(tok.encode(img), codes)


def test_errors():
    space = TokenSpace.tiny()
    tok = ColorGridTokenizer(space, patch=8)
    with pytest.raises(ValueError, match="multiple of patch"):
        tok.encode(np.zeros((12, 16, 3), np.uint8))
    with pytest.raises(ValueError, match="uint8"):
        tok.encode(np.zeros((16, 16, 3), np.float32))
    with pytest.raises(ValueError, match="outside"):
        tok.decode(np.zeros(4, np.int32), 16, 16)
    with pytest.raises(ValueError, match="vision_size"):
        ColorGridTokenizer(TokenSpace.tiny(vision_size=64))
