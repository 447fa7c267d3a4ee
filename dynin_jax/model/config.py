"""Backbone configuration (SPEC §1): LLaDA-8B topology, presets that differ only in sizes.

    cfg = ModelConfig.preset("tiny", vocab_size=TokenSpace.tiny().total)
    cfg = ModelConfig.b8(vocab_size=139520, dtype="bfloat16", attention_impl="cudnn")
"""

from __future__ import annotations

import dataclasses
import difflib
from typing import Any

import jax.numpy as jnp

from dynin_jax.model.remat import check_policy_name

DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16, "float16": jnp.float16}
ATTENTION_IMPLS = ("xla", "cudnn")

# Sizes only. MLP width is 3 x d_model in every preset, as in LLaDA-8B (12288 = 3 x 4096).
# Parameter counts (non-embedding, i.e. without wte and head):
#   tiny  ~0.85M  (1.06M total with the tiny token space, vocab 800)
#   mini  ~11.5M  (18.7M with the compact token space, vocab 9344)
#   base  ~27.3M  (36.8M with the compact token space)
#   small ~92.0M  (106M with the compact space; 306M with the Dynin-Omni vocabulary)
#   1b    ~0.981B
#   8b    6.98B   (8.116B total at Dynin-Omni vocab 138752; 8.123B at 139520)
_PRESET_SIZES: dict[str, dict[str, int]] = {
    "tiny": dict(d_model=128, n_layers=4, n_heads=4, head_dim=32, mlp_hidden=384),
    "mini": dict(d_model=384, n_layers=6, n_heads=6, head_dim=64, mlp_hidden=1152),
    "base": dict(d_model=512, n_layers=8, n_heads=8, head_dim=64, mlp_hidden=1536),
    "small": dict(d_model=768, n_layers=12, n_heads=12, head_dim=64, mlp_hidden=2304),
    "1b": dict(d_model=2048, n_layers=18, n_heads=16, head_dim=128, mlp_hidden=6144),
    "8b": dict(d_model=4096, n_layers=32, n_heads=32, head_dim=128, mlp_hidden=12288),
}
PRESETS: tuple[str, ...] = tuple(_PRESET_SIZES)


def _closest(name: str, options) -> str:
    close = difflib.get_close_matches(str(name), list(options), n=1)
    return f"; did you mean {close[0]!r}?" if close else ""


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Sizes and numerics of the masked-diffusion transformer.

    Attributes:
      vocab_size: V, rows of `wte` and columns of the (untied) head.
      d_model: D, residual width.
      n_layers: L, number of blocks (parameters are always stacked over this axis).
      n_heads, head_dim: N x H; q/k/v project D -> N*H (no GQA). D need not equal N*H.
      mlp_hidden: F, SwiGLU hidden width.
      rope_theta: RoPE base; rms_eps: RMSNorm epsilon.
      max_seq_len: longest sequence the forward accepts.
      dtype: compute dtype ("bfloat16" on GPU); param_dtype: dtype of the stored (master) weights.
      attention_impl: "xla" (any platform, any mask) or "cudnn" (GPU, bf16/fp16, right padding only).
      scan_layers: `lax.scan` over layers (fast compile) or a Python loop (same params, same result).
      remat_policy: key of `REMAT_POLICIES`.
      init_std: std of the normal init of embedding, projections and head.
    """

    vocab_size: int
    d_model: int
    n_layers: int
    n_heads: int
    head_dim: int
    mlp_hidden: int
    rope_theta: float = 500000.0
    rms_eps: float = 1e-5
    max_seq_len: int = 4096
    dtype: str = "float32"
    param_dtype: str = "float32"
    attention_impl: str = "xla"
    scan_layers: bool = True
    remat_policy: str = "none"
    init_std: float = 0.02

    def __post_init__(self):
        for f in ("vocab_size", "d_model", "n_layers", "n_heads", "head_dim", "mlp_hidden", "max_seq_len"):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
                raise ValueError(f"ModelConfig.{f}={v!r} must be a positive int")
        if self.head_dim % 2:
            raise ValueError(f"ModelConfig.head_dim={self.head_dim} must be even (RoPE rotates half-split pairs)")
        for f in ("rope_theta", "rms_eps"):
            if not float(getattr(self, f)) > 0:
                raise ValueError(f"ModelConfig.{f}={getattr(self, f)!r} must be > 0")
        if not float(self.init_std) >= 0:
            raise ValueError(f"ModelConfig.init_std={self.init_std!r} must be >= 0")
        for f in ("dtype", "param_dtype"):
            if getattr(self, f) not in DTYPES:
                raise ValueError(f"ModelConfig.{f}={getattr(self, f)!r} must be one of {sorted(DTYPES)}"
                                 f"{_closest(getattr(self, f), DTYPES)}")
        if self.attention_impl not in ATTENTION_IMPLS:
            raise ValueError(f"ModelConfig.attention_impl={self.attention_impl!r} must be one of "
                             f"{ATTENTION_IMPLS}{_closest(self.attention_impl, ATTENTION_IMPLS)}")
        if self.attention_impl == "cudnn":
            if self.dtype not in ("bfloat16", "float16"):
                raise ValueError(f"ModelConfig.attention_impl='cudnn' needs dtype 'bfloat16' or 'float16', "
                                 f"got ModelConfig.dtype={self.dtype!r}")
            if self.head_dim % 8 or self.head_dim > 256:
                raise ValueError(f"ModelConfig.attention_impl='cudnn' needs head_dim <= 256 and a multiple of 8, "
                                 f"got ModelConfig.head_dim={self.head_dim}")
        if not isinstance(self.scan_layers, bool):
            raise ValueError(f"ModelConfig.scan_layers={self.scan_layers!r} must be a bool")
        check_policy_name(self.remat_policy, field="ModelConfig.remat_policy")

    # ---- presets ------------------------------------------------------------------------------
    @classmethod
    def preset(cls, name: str, vocab_size: int, **overrides: Any) -> "ModelConfig":
        """A named size preset (`PRESETS`) with any field overridden."""
        if name not in _PRESET_SIZES:
            raise ValueError(f"unknown model preset {name!r}; expected one of {list(PRESETS)}"
                             f"{_closest(name, PRESETS)}")
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = [k for k in overrides if k not in fields]
        if unknown:
            raise ValueError(f"unknown ModelConfig field(s) {unknown}{_closest(unknown[0], fields)}")
        kw = dict(_PRESET_SIZES[name], vocab_size=vocab_size)
        kw.update(overrides)
        return cls(**kw)

    @classmethod
    def tiny(cls, vocab_size: int, **overrides: Any) -> "ModelConfig":
        return cls.preset("tiny", vocab_size, **overrides)

    @classmethod
    def small(cls, vocab_size: int, **overrides: Any) -> "ModelConfig":
        return cls.preset("small", vocab_size, **overrides)

    @classmethod
    def b1(cls, vocab_size: int, **overrides: Any) -> "ModelConfig":
        return cls.preset("1b", vocab_size, **overrides)

    @classmethod
    def b8(cls, vocab_size: int, **overrides: Any) -> "ModelConfig":
        return cls.preset("8b", vocab_size, **overrides)

    def replace(self, **kw: Any) -> "ModelConfig":
        fields = {f.name for f in dataclasses.fields(self)}
        unknown = [k for k in kw if k not in fields]
        if unknown:
            raise ValueError(f"unknown ModelConfig field(s) {unknown}{_closest(unknown[0], fields)}")
        return dataclasses.replace(self, **kw)

    # ---- derived ------------------------------------------------------------------------------
    @property
    def qkv_width(self) -> int:
        """N * H, the width of the q/k/v projections."""
        return self.n_heads * self.head_dim

    @property
    def compute_dtype(self):
        return DTYPES[self.dtype]

    @property
    def weight_dtype(self):
        return DTYPES[self.param_dtype]

    def params_per_layer(self) -> int:
        d, a, f = self.d_model, self.qkv_width, self.mlp_hidden
        return 2 * d + 4 * d * a + 3 * d * f  # two norms, q/k/v/out, gate/up/down

    def num_params(self, *, include_embeddings: bool = True) -> int:
        """Analytic parameter count; `include_embeddings=False` leaves out wte and the head."""
        n = self.n_layers * self.params_per_layer() + self.d_model  # + ln_f
        if include_embeddings:
            n += 2 * self.vocab_size * self.d_model  # untied wte and head
        return n
