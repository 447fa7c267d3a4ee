"""MAGViT-v2 shapes (x16 at 128/256/336 px and x8, with a narrow config), param layout, bf16, and
clear errors on bad input."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dynin_jax.tokenizers.vision import magvit
from dynin_jax.tokenizers.vision.magvit_config import MagvitConfig
from dynin_jax.tokens import TokenSpace

NARROW16 = MagvitConfig(ch=8, ch_mult=(1, 1, 2, 2, 2), num_res_blocks=1, dec_ch_mult=(1, 1, 2, 2, 2),
                        dec_num_res_blocks=1, z_channels=13, num_groups=4)
SPACE = TokenSpace.dynin_omni()
features = jax.jit(magvit.encoder_features, static_argnums=2)


@pytest.fixture(scope="module")
def params16():
    return magvit.init_params(NARROW16, jax.random.key(0))


@pytest.mark.parametrize("size,tokens", [(128, 64), (256, 256), (336, 441)])
def test_x16_token_counts(params16, size, tokens):
    img = np.random.default_rng(size).integers(0, 256, (2, size, size, 3), dtype=np.uint8)
    ids = magvit.encode(params16, img, NARROW16, vision_start=SPACE.vision_start)
    assert ids.shape == (2, tokens) and ids.dtype == jnp.int32
    lo, hi = SPACE.range(1)
    assert int(ids.min()) >= lo and int(ids.max()) < hi
    out = magvit.decode(params16, ids, NARROW16, vision_start=SPACE.vision_start)
    assert out.shape == (2, size, size, 3) and out.dtype == jnp.uint8


def test_raster_order_and_non_square(params16):
    """Token t of row-major order is the latent at (t // w, t % w): compare with the feature map."""
    img = np.random.default_rng(3).integers(0, 256, (1, 64, 96, 3), dtype=np.uint8)
    z = np.asarray(features(params16, magvit.images_to_unit(jnp.asarray(img)), NARROW16))
    assert z.shape == (1, 4, 6, 13)
    bits = (z[0] > 0).astype(np.int64)
    want = (bits * (2 ** np.arange(12, -1, -1))).sum(-1).reshape(-1)
    ids = np.asarray(magvit.encode(params16, img, NARROW16))
    assert np.array_equal(ids[0], want)
    assert magvit.decode(params16, ids, NARROW16, grid=(4, 6)).shape == (1, 64, 96, 3)


def test_x8_small_preset_and_param_count():
    cfg = MagvitConfig.small(downsample=8, ch=8, bits=8, num_res_blocks=1, num_groups=4)
    assert cfg.downsample == 8 and cfg.codebook_size == 256
    p = magvit.init_params(cfg, jax.random.key(1))
    img = np.zeros((1, 32, 32, 3), np.uint8)
    assert magvit.encode(p, img, cfg).shape == (1, 16)
    assert magvit.count_params(p) == magvit.count_params(magvit.abstract_params(cfg))
    assert "nin_shortcut" in p["encoder"]["down"]["2"]["block"]["0"]  # 8 -> 16 channels
    assert "downsample" not in p["encoder"]["down"]["3"] and "upsample" not in p["decoder"]["up"]["0"]


def test_bf16_stays_close_to_f32():
    cfg = MagvitConfig.small(downsample=4, ch=8, bits=6, num_res_blocks=1, num_groups=4)
    params = magvit.init_params(cfg, jax.random.key(2))
    img = np.random.default_rng(5).integers(0, 256, (2, 16, 16, 3), dtype=np.uint8)
    x = magvit.images_to_unit(jnp.asarray(img))
    z32 = features(params, x, cfg)
    z16 = features(params, x, cfg.replace(dtype="bfloat16"))
    assert z16.dtype == jnp.float32
    scale = float(jnp.std(z32))
    assert float(jnp.max(jnp.abs(z16 - z32))) < 0.1 * scale + 1e-3
    assert float(jnp.mean((z16 > 0) == (z32 > 0))) > 0.9


def test_bad_inputs_raise_clear_errors(params16):
    good = np.zeros((1, 32, 32, 3), np.uint8)
    with pytest.raises(ValueError, match="must be uint8"):
        magvit.encode(params16, good.astype(np.float32), NARROW16)
    with pytest.raises(ValueError, match="multiple of the downsampling factor 16"):
        magvit.encode(params16, np.zeros((1, 40, 32, 3), np.uint8), NARROW16)
    with pytest.raises(ValueError, match=r"uint8\[B, H, W, 3\], got shape \[1, 32, 32, 4\]"):
        magvit.encode(params16, np.zeros((1, 32, 32, 4), np.uint8), NARROW16)
    with pytest.raises(ValueError, match=r"got shape \[32, 32, 3\]"):
        magvit.encode(params16, good[0], NARROW16)
    with pytest.raises(ValueError, match="not a square grid"):
        magvit.decode(params16, np.zeros((1, 6), np.int32), NARROW16)
    with pytest.raises(ValueError, match="vision ids outside"):
        magvit.decode(params16, np.full((1, 4), 8192, np.int32), NARROW16)
    with pytest.raises(ValueError, match="integer"):
        magvit.decode(params16, np.zeros((1, 4), np.float32), NARROW16)


def test_config_validation():
    with pytest.raises(ValueError, match="num_res_blocks=.* has 2 entries; expected 3"):
        MagvitConfig(ch_mult=(1, 2, 2), num_res_blocks=(1, 1), dec_ch_mult=(1, 2, 2), dec_num_res_blocks=1)
    with pytest.raises(ValueError, match="not divisible by num_groups=32"):
        MagvitConfig.small(ch=16)
    with pytest.raises(ValueError, match="downsample=32"):
        MagvitConfig.small(downsample=32)
    with pytest.raises(ValueError, match="dtype"):
        MagvitConfig(dtype="float16")
    cfg = MagvitConfig.small(downsample=16)
    assert MagvitConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="unknown keys"):
        MagvitConfig.from_dict({"bogus": 1})
    up = MagvitConfig.upstream()
    assert (up.downsample, up.codebook_size, up.num_tokens(336, 336)) == (16, 8192, 441)
