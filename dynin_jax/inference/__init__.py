"""Inference (paper §3.4-3.5, SPEC §7): masked-diffusion decoding with context reuse, the six
compositions, world-model reranking, and the batched `Policy`."""

from dynin_jax.inference.compose import (
    COMPOSITIONS,
    DEFAULT_COMPOSITION,
    ComposeOutput,
    Composer,
    QueryInputs,
    composition_spec,
)
from dynin_jax.inference.decode import (
    ACTION_PRESETS,
    Backbone,
    DecodeResult,
    DecodeSettings,
    Decoder,
    SpanOutput,
    SpanSchedule,
    fused_decode_params,
    is_fused_params,
    make_decoder,
    max_steps,
    model_backbone,
    span_vocab,
)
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
    "ACTION_PRESETS", "Backbone", "DecodeResult", "DecodeSettings", "Decoder", "SpanOutput", "SpanSchedule",
    "fused_decode_params", "is_fused_params", "make_decoder", "max_steps", "model_backbone", "span_vocab",
    "DecodeLayout", "build_query", "joint_layout", "single_layout",
    "VISION_TOKENIZERS", "ExecutionSettings", "Policy", "RecedingHorizon", "register_vision_tokenizer",
    "RerankResult", "RerankSettings",
]
