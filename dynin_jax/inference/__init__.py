"""Inference (paper §3.4-3.5, SPEC §7): masked-diffusion decoding with context reuse, the six
compositions, world-model reranking, and the batched `Policy`."""

from dynin_jax.inference.backbone import Backbone, fused_decode_params, is_fused_params, model_backbone
from dynin_jax.inference.compose import (
    COMPOSITIONS,
    DEFAULT_COMPOSITION,
    ComposeOutput,
    Composer,
    QueryInputs,
    composition_spec,
)
from dynin_jax.inference.decode import DecodeResult, Decoder, SpanOutput, make_decoder, span_vocab
from dynin_jax.inference.decode_settings import ACTION_PRESETS, CACHE_MODES, DecodeSettings, SpanSchedule, max_steps
from dynin_jax.inference.layouts import DecodeLayout, build_query, joint_layout, single_layout
from dynin_jax.inference.policy import (
    VISION_TOKENIZERS,
    ExecutionSettings,
    Policy,
    RecedingHorizon,
    register_vision_tokenizer,
)
from dynin_jax.inference.rerank import RerankResult, RerankSettings

__all__ = [
    "COMPOSITIONS", "DEFAULT_COMPOSITION", "ComposeOutput", "Composer", "QueryInputs", "composition_spec",
    "ACTION_PRESETS", "CACHE_MODES", "Backbone", "DecodeResult", "DecodeSettings", "Decoder", "SpanOutput",
    "SpanSchedule",
    "fused_decode_params", "is_fused_params", "make_decoder", "max_steps", "model_backbone", "span_vocab",
    "DecodeLayout", "build_query", "joint_layout", "single_layout",
    "VISION_TOKENIZERS", "ExecutionSettings", "Policy", "RecedingHorizon", "register_vision_tokenizer",
    "RerankResult", "RerankSettings",
]
