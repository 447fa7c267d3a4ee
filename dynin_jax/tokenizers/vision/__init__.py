"""Vision tokenizers. `color_grid` is the deterministic tiny-space tokenizer; MAGViT-v2 LFQ lands here too."""

from dynin_jax.tokenizers.vision.color_grid import ColorGridTokenizer

__all__ = ["ColorGridTokenizer"]
