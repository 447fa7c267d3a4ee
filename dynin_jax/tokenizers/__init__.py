"""Tokenizers (SPEC §3): actions, sensors and text into the shared `TokenSpace`.

The vision tokenizer lives in `dynin_jax.tokenizers.vision` and is not imported here (it pulls in flax).
"""

from dynin_jax.tokenizers.action import (
    ActionStats,
    actions_to_bins,
    bins_to_normalized,
    detokenize_actions,
    detokenize_with_stats,
    normalize_actions,
    normalize_with_stats,
    tokenize_actions,
    tokenize_with_stats,
    uniform_detokenize,
    uniform_tokenize,
    unnormalize_actions,
)
from dynin_jax.tokenizers.sensor import SensorSpec, detokenize_sensor, resample_to_timestamps, tokenize_sensor
from dynin_jax.tokenizers.text import (
    ByteTokenizer,
    HFTokenizer,
    TextTokenizer,
    encode_instruction,
    load_text_tokenizer,
)

__all__ = [
    "ActionStats", "actions_to_bins", "bins_to_normalized", "detokenize_actions", "detokenize_with_stats",
    "normalize_actions", "normalize_with_stats", "tokenize_actions", "tokenize_with_stats", "uniform_detokenize", "uniform_tokenize",
    "unnormalize_actions",
    "SensorSpec", "detokenize_sensor", "resample_to_timestamps", "tokenize_sensor",
    "ByteTokenizer", "HFTokenizer", "TextTokenizer", "encode_instruction", "load_text_tokenizer",
]
