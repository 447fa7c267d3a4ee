"""MAGViT-v2 encoder, LFQ and decoder as pure functions of a params pytree (upstream_architecture §5).

    params = init_params(cfg, key)
    ids = encode(params, images_uint8, cfg, vision_start=space.vision_start)   # int32[B, h*w]
    images = decode(params, ids, cfg, vision_start=space.vision_start)         # uint8[B, H, W, 3]

Images are uint8[B, H, W, 3] with H, W multiples of `cfg.downsample`, mapped to [-1, 1]
(upstream Normalize(0.5, 0.5)); tokens are in raster order (row-major over the h x w latent grid)
and offset by `vision_start` into the vision block of a TokenSpace. `encode`/`decode` are jitted
(one compile per shape); the config is a static argument.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from dynin_jax.tokenizers.vision import lfq
from dynin_jax.tokenizers.vision import magvit_layers as L
from dynin_jax.tokenizers.vision.magvit_config import MagvitConfig


# ---- params ---------------------------------------------------------------------------------------
def init_params(cfg: MagvitConfig, key) -> dict:
    """Nested dict of float32 arrays (numpy, drawn on the host from `key`); paths mirror the
    upstream state dict (see magvit_import)."""
    return _build_params(cfg, L.ParamMaker(key))


def abstract_params(cfg: MagvitConfig):
    """ShapeDtypeStructs of `init_params(cfg, key)` (no allocation)."""
    return _build_params(cfg, L.ParamMaker(abstract=True))


def _build_params(cfg: MagvitConfig, mk: L.ParamMaker) -> dict:
    ch, z = cfg.ch, cfg.z_channels
    enc: dict = {"conv_in": L.init_conv(mk, cfg.in_channels, ch), "down": {}}
    in_mult = (1,) + cfg.ch_mult
    for lvl, mult in enumerate(cfg.ch_mult):
        block_in, block_out = ch * in_mult[lvl], ch * mult
        blocks = {}
        for b in range(cfg.num_res_blocks[lvl]):
            blocks[str(b)] = L.init_resnet_block(mk, block_in, block_out)
            block_in = block_out
        enc["down"][str(lvl)] = {"block": blocks}
        if lvl != len(cfg.ch_mult) - 1:
            enc["down"][str(lvl)]["downsample"] = {"conv": L.init_conv(mk, block_in, block_in)}
    c_mid = ch * cfg.ch_mult[-1]
    enc["mid"] = _init_mid(mk, c_mid)
    enc.update(norm_out=L.init_norm(mk, c_mid), conv_out=L.init_conv(mk, c_mid, z),
               quant_conv=L.init_conv(mk, z, z, 1))

    block_in = ch * cfg.dec_ch_mult[-1]
    dec: dict = {"post_quant_conv": L.init_conv(mk, z, z, 1), "conv_in": L.init_conv(mk, z, block_in),
                 "mid": _init_mid(mk, block_in), "up": {}}
    for lvl in reversed(range(len(cfg.dec_ch_mult))):
        block_out = ch * cfg.dec_ch_mult[lvl]
        blocks = {}
        for b in range(cfg.dec_num_res_blocks[lvl]):
            blocks[str(b)] = L.init_resnet_block(mk, block_in, block_out)
            block_in = block_out
        dec["up"][str(lvl)] = {"block": blocks}
        if lvl != 0:
            dec["up"][str(lvl)]["upsample"] = {"conv": L.init_conv(mk, block_in, block_in)}
    dec.update(norm_out=L.init_norm(mk, block_in), conv_out=L.init_conv(mk, block_in, cfg.in_channels))
    return {"encoder": enc, "decoder": dec}


def _init_mid(mk, c):
    return {"block_1": L.init_resnet_block(mk, c, c), "attn_1": L.init_attn_block(mk, c),
            "block_2": L.init_resnet_block(mk, c, c)}


def count_params(params) -> int:
    return int(sum(np.prod(x.shape) for x in jax.tree.leaves(params)))


# ---- networks -------------------------------------------------------------------------------------
def _cast(tree, dtype):
    return jax.tree.map(lambda x: x.astype(dtype), tree)


def _mid(p, h, cfg):
    kw = dict(groups=cfg.num_groups, eps=cfg.eps)
    h = L.resnet_block(p["block_1"], h, **kw)
    h = L.attn_block(p["attn_1"], h, **kw)
    return L.resnet_block(p["block_2"], h, **kw)


def encoder_features(params, x_bhwc, cfg: MagvitConfig):
    """x: float[B, H, W, C_in] in [-1, 1] -> pre-quantization latents float32[B, H/f, W/f, bits]
    (after `quant_conv`, as upstream `encoder(x)`)."""
    dt = jnp.dtype(cfg.dtype)
    p = _cast(params["encoder"], dt)
    kw = dict(groups=cfg.num_groups, eps=cfg.eps)
    h = L.conv2d(p["conv_in"], x_bhwc.astype(dt))
    for lvl in range(len(cfg.ch_mult)):
        level = p["down"][str(lvl)]
        for b in range(cfg.num_res_blocks[lvl]):
            h = L.resnet_block(level["block"][str(b)], h, **kw)
        if "downsample" in level:
            h = L.downsample(level["downsample"], h)
    h = _mid(p["mid"], h, cfg)
    h = L.conv2d(p["conv_out"], jax.nn.silu(L.group_norm(p["norm_out"], h, **kw)))
    # the 1x1 quant conv decides the code signs: keep it in f32
    return L.conv2d(_cast(params["encoder"]["quant_conv"], jnp.float32), h.astype(jnp.float32))


def decoder_forward(params, codes_bhwk, cfg: MagvitConfig):
    """codes: float[B, h, w, bits] (LFQ codes in {-1, +1}, or straight-through values) ->
    float32[B, h*f, w*f, C_in], nominally in [-1, 1]."""
    dt = jnp.dtype(cfg.dtype)
    p = _cast(params["decoder"], dt)
    kw = dict(groups=cfg.num_groups, eps=cfg.eps)
    h = L.conv2d(p["post_quant_conv"], codes_bhwk.astype(dt))
    h = L.conv2d(p["conv_in"], h)
    h = _mid(p["mid"], h, cfg)
    for lvl in reversed(range(len(cfg.dec_ch_mult))):
        level = p["up"][str(lvl)]
        for b in range(cfg.dec_num_res_blocks[lvl]):
            h = L.resnet_block(level["block"][str(b)], h, **kw)
        if "upsample" in level:
            h = L.upsample(level["upsample"], h)
    h = L.conv2d(p["conv_out"], jax.nn.silu(L.group_norm(p["norm_out"], h, **kw)))
    return h.astype(jnp.float32)


def autoencode(params, x_bhwc, cfg: MagvitConfig):
    """Training forward pass: x in [-1, 1] -> (reconstruction float32[B, H, W, C], latents z
    float32[B, h, w, bits], code indices int32[B, h, w]); gradients pass the LFQ straight through."""
    z = encoder_features(params, x_bhwc, cfg)
    q, idx = lfq.quantize(z)
    return decoder_forward(params, q, cfg), z, idx


# ---- uint8 images <-> global token ids ------------------------------------------------------------
def images_to_unit(images_uint8):
    """uint8 [0, 255] -> float32 [-1, 1]."""
    return images_uint8.astype(jnp.float32) / 127.5 - 1.0


def unit_to_images(x):
    """float [-1, 1] -> uint8 (clipped, rounded)."""
    return jnp.round(jnp.clip((x + 1.0) * 127.5, 0.0, 255.0)).astype(jnp.uint8)


def check_images(images, cfg: MagvitConfig) -> None:
    """Raise ValueError unless `images` is uint8[B, H, W, C_in] with H, W multiples of the factor."""
    shape, dtype = tuple(getattr(images, "shape", ())), getattr(images, "dtype", None)
    if dtype != np.uint8:
        raise ValueError(f"images must be uint8 in [0, 255], got dtype {dtype}")
    if len(shape) != 4 or shape[-1] != cfg.in_channels:
        raise ValueError(f"images must be uint8[B, H, W, {cfg.in_channels}], got shape {list(shape)}")
    cfg.num_tokens(shape[1], shape[2])


@dataclasses.dataclass(frozen=True)
class _Static:
    cfg: MagvitConfig
    vision_start: int
    grid: tuple[int, int] = (0, 0)


def _encode_impl(params, images, static: _Static):
    z = encoder_features(params, images_to_unit(images), static.cfg)
    idx = lfq.codes_to_index(z)
    return idx.reshape(idx.shape[0], -1) + jnp.int32(static.vision_start)


def _decode_impl(params, ids, static: _Static):
    cfg = static.cfg
    h, w = static.grid
    code = jnp.clip(ids.astype(jnp.int32) - static.vision_start, 0, cfg.codebook_size - 1)
    q = lfq.index_to_codes(code.reshape(ids.shape[0], h, w), cfg.bits)
    return unit_to_images(decoder_forward(params, q, cfg))


def _reconstruct_impl(params, images, static: _Static):
    z = encoder_features(params, images_to_unit(images), static.cfg)
    idx = lfq.codes_to_index(z)
    codes = jnp.where(z > 0, 1.0, -1.0)  # exact codes, as decode(encode(x)) sees them
    x_hat = decoder_forward(params, codes, static.cfg)
    return unit_to_images(x_hat), idx.reshape(idx.shape[0], -1) + jnp.int32(static.vision_start)


_encode_jit = jax.jit(_encode_impl, static_argnums=2)
_decode_jit = jax.jit(_decode_impl, static_argnums=2)
_reconstruct_jit = jax.jit(_reconstruct_impl, static_argnums=2)


def encode(params, images, cfg: MagvitConfig, *, vision_start: int = 0):
    """images: uint8[B, H, W, 3] -> int32[B, (H/f)*(W/f)] global ids (code + vision_start), raster
    order. f = cfg.downsample (16 upstream: 256 px -> 256 tokens, 336 -> 441, 128 -> 64)."""
    check_images(images, cfg)
    return _encode_jit(params, images, _Static(cfg, int(vision_start)))


def token_grid(num_tokens: int, grid: tuple[int, int] | None) -> tuple[int, int]:
    if grid is None:
        side = math.isqrt(num_tokens)
        if side * side != num_tokens:
            raise ValueError(f"{num_tokens} tokens are not a square grid; pass grid=(h, w)")
        return side, side
    h, w = (int(g) for g in grid)
    if h * w != num_tokens:
        raise ValueError(f"grid={grid} holds {h * w} tokens, ids have {num_tokens}")
    return h, w


def decode(params, ids, cfg: MagvitConfig, *, grid: tuple[int, int] | None = None,
           vision_start: int = 0):
    """ids: int[B, N] global vision ids (raster order) -> uint8[B, h*f, w*f, 3]. The latent grid
    (h, w) defaults to a square (upstream `get_codebook_entry`)."""
    shape = tuple(getattr(ids, "shape", ()))
    if len(shape) != 2:
        raise ValueError(f"ids must be int[B, N], got shape {list(shape)}")
    if not jnp.issubdtype(ids.dtype, jnp.integer):
        raise ValueError(f"ids must be an integer array, got dtype {ids.dtype}")
    try:
        a = np.asarray(ids)
    except jax.errors.TracerArrayConversionError:  # inside a jit: ids are clipped instead
        a = None
    if a is not None:
        lo, hi = vision_start, vision_start + cfg.codebook_size
        if a.size and (a.min() < lo or a.max() >= hi):
            raise ValueError(f"vision ids outside [{lo}, {hi}) (vision_start={vision_start}, "
                             f"{cfg.codebook_size} codes): found [{a.min()}, {a.max()}]")
    return _decode_jit(params, ids, _Static(cfg, int(vision_start), token_grid(shape[1], grid)))


def reconstruct(params, images, cfg: MagvitConfig, *, vision_start: int = 0):
    """uint8 images -> (uint8 reconstructions, int32 ids): encode then decode in one jitted call."""
    check_images(images, cfg)
    return _reconstruct_jit(params, images, _Static(cfg, int(vision_start)))


@dataclasses.dataclass(frozen=True)
class MagvitTokenizer:
    """A config and a vision offset bound to the pure functions: `tok.encode(params, images)`."""

    cfg: MagvitConfig
    vision_start: int = 0

    def num_tokens(self, height: int, width: int) -> int:
        return self.cfg.num_tokens(height, width)

    def encode(self, params, images):
        return encode(params, images, self.cfg, vision_start=self.vision_start)

    def decode(self, params, ids, grid=None):
        return decode(params, ids, self.cfg, grid=grid, vision_start=self.vision_start)
