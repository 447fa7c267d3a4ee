"""Vision tokenizers.

`color_grid` is the deterministic tiny-space tokenizer. MAGViT-v2 with lookup-free quantization
(upstream_architecture.md §5): `magvit` (encoder/decoder as pure functions of params; `encode`,
`decode`), `lfq` (index math, losses), `magvit_import` (upstream PyTorch weights),
`checkpoint_io.load_tokenizer` (a frozen tokenizer by path for the main trainer), `image_metrics` (PSNR, SSIM of
reconstructions). Its trainer is dynin_jax/train/tokenizer/ (`python train.py --config configs/tokenizer_mjx.py`).
"""

from dynin_jax.tokenizers.vision.checkpoint_io import load_tokenizer
from dynin_jax.tokenizers.vision.color_grid import ColorGridTokenizer
from dynin_jax.tokenizers.vision.magvit import MagvitTokenizer, decode, encode, init_params
from dynin_jax.tokenizers.vision.magvit_config import MagvitConfig

__all__ = ["ColorGridTokenizer", "MagvitConfig", "MagvitTokenizer", "decode", "encode", "init_params",
           "load_tokenizer"]
