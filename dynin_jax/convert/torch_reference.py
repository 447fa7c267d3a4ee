"""A compact PyTorch LLaDA (upstream_architecture.md §1.3) that loads an exported directory.

    from dynin_jax.convert.torch_reference import LLaDAModelLM
    model = LLaDAModelLM.from_pretrained("hf/tiny")             # dtype of the stored tensors
    logits = model(input_ids, attention_mask)                    # fp32[B, L, V]

    python -m dynin_jax.convert.torch_reference hf/tiny --ids 256,72,105,257

Self-contained (torch, safetensors, the standard library; no JAX), with the upstream module tree
and state-dict keys (`model.transformer.{wte, blocks.N.*, ln_f, ff_out}`). Forward semantics are
those of the JAX model: RMSNorm in fp32, cast back, then times the weight; NeoX RoPE in fp32 with
inv_freq = 1/theta^(arange(0,H,2)/H) computed in float64 and rounded once; bidirectional attention
where pad positions are masked as keys and their query rows come out 0; SwiGLU
`ff_out(silu(ff_proj h) * up_proj h)`; untied head. Upstream computes inv_freq in fp32 and gives
pad query rows a uniform average instead of 0; valid positions agree.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

OPTIONAL_PREFIXES = ("video_token_merger.",)


@dataclasses.dataclass(frozen=True)
class LLaDAConfig:
    d_model: int
    n_layers: int
    n_heads: int
    head_dim: int
    mlp_hidden_size: int
    vocab_size: int
    rope_theta: float = 500000.0
    rms_norm_eps: float = 1e-5
    max_sequence_length: int = 4096
    weight_tying: bool = False

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "LLaDAConfig":
        missing = [k for k in ("d_model", "n_layers", "n_heads") if k not in d]
        if missing:
            raise ValueError(f"LLaDA config lacks {missing}")
        n_kv = d.get("n_kv_heads")
        if n_kv not in (None, d["n_heads"]):
            raise ValueError(f"n_kv_heads={n_kv} != n_heads={d['n_heads']}: grouped-query attention unsupported")
        return cls(d_model=d["d_model"], n_layers=d["n_layers"], n_heads=d["n_heads"],
                   head_dim=d.get("head_dim") or d["d_model"] // d["n_heads"],
                   mlp_hidden_size=d.get("mlp_hidden_size") or d.get("mlp_ratio", 4) * d["d_model"],
                   vocab_size=d.get("embedding_size") or d["vocab_size"],
                   rope_theta=float(d.get("rope_theta", 10000.0)), rms_norm_eps=float(d.get("rms_norm_eps", 1e-5)),
                   max_sequence_length=int(d.get("max_sequence_length", 4096)),
                   weight_tying=bool(d.get("weight_tying", False)))


class RMSNorm(nn.Module):
    def __init__(self, dim: int, eps: float):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x32 = x.float()
        y = x32 * torch.rsqrt(x32.pow(2).mean(-1, keepdim=True) + self.eps)
        return y.to(x.dtype) * self.weight.to(x.dtype)


def rope_cos_sin(positions: torch.Tensor, head_dim: int, theta: float) -> tuple[torch.Tensor, torch.Tensor]:
    """positions int[B, L] -> cos, sin fp32[B, 1, L, H] (emb = cat(freqs, freqs))."""
    inv_freq = (1.0 / theta ** (torch.arange(0, head_dim, 2, dtype=torch.float64) / head_dim)).float()
    freqs = positions.float()[..., None] * inv_freq.to(positions.device)
    emb = torch.cat([freqs, freqs], dim=-1)[:, None]
    return emb.cos(), emb.sin()


def apply_rope(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """x [B, N, L, H] rotated in fp32 (NeoX half split), returned in x's dtype."""
    x32 = x.float()
    x1, x2 = x32.chunk(2, dim=-1)
    return (x32 * cos + torch.cat([-x2, x1], dim=-1) * sin).to(x.dtype)


class LLaDABlock(nn.Module):
    """`LLaDALlamaBlock`: pre-norm attention and SwiGLU MLP, no biases."""

    def __init__(self, c: LLaDAConfig):
        super().__init__()
        a = c.n_heads * c.head_dim
        self.n_heads, self.head_dim = c.n_heads, c.head_dim
        self.attn_norm = RMSNorm(c.d_model, c.rms_norm_eps)
        self.q_proj = nn.Linear(c.d_model, a, bias=False)
        self.k_proj = nn.Linear(c.d_model, a, bias=False)
        self.v_proj = nn.Linear(c.d_model, a, bias=False)
        self.attn_out = nn.Linear(a, c.d_model, bias=False)
        self.ff_norm = RMSNorm(c.d_model, c.rms_norm_eps)
        self.ff_proj = nn.Linear(c.d_model, c.mlp_hidden_size, bias=False)
        self.up_proj = nn.Linear(c.d_model, c.mlp_hidden_size, bias=False)
        self.ff_out = nn.Linear(c.mlp_hidden_size, c.d_model, bias=False)

    def forward(self, x, cos, sin, valid):
        b, l, _ = x.shape
        h = self.attn_norm(x)
        q, k, v = (p(h).view(b, l, self.n_heads, self.head_dim).transpose(1, 2)
                   for p in (self.q_proj, self.k_proj, self.v_proj))
        q, k = apply_rope(q, cos, sin), apply_rope(k, cos, sin)
        mask = None if valid is None else valid[:, None, None, :]  # pad keys get no weight
        ctx = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, is_causal=False,
                                             scale=1.0 / math.sqrt(self.head_dim))
        if valid is not None:  # pad query rows are 0 (a fully masked row would be NaN)
            ctx = torch.where(valid[:, None, :, None], ctx, torch.zeros((), dtype=ctx.dtype))
        x = x + self.attn_out(ctx.transpose(1, 2).reshape(b, l, -1))
        h = self.ff_norm(x)
        return x + self.ff_out(F.silu(self.ff_proj(h)) * self.up_proj(h))


class LLaDAModel(nn.Module):
    def __init__(self, c: LLaDAConfig):
        super().__init__()
        parts = {"wte": nn.Embedding(c.vocab_size, c.d_model),
                 "blocks": nn.ModuleList(LLaDABlock(c) for _ in range(c.n_layers)),
                 "ln_f": RMSNorm(c.d_model, c.rms_norm_eps)}
        if not c.weight_tying:
            parts["ff_out"] = nn.Linear(c.d_model, c.vocab_size, bias=False)
        self.transformer = nn.ModuleDict(parts)


class LLaDAModelLM(nn.Module):
    def __init__(self, config: LLaDAConfig):
        super().__init__()
        self.config = config
        self.model = LLaDAModel(config)

    def final_hidden(self, input_ids: torch.Tensor, attention_mask: torch.Tensor | None = None,
                     positions: torch.Tensor | None = None) -> torch.Tensor:
        """input_ids int[B, L]; attention_mask [B, L] (nonzero = real token) -> hidden [B, L, D]."""
        c, t = self.config, self.model.transformer
        b, l = input_ids.shape
        if l > c.max_sequence_length:
            raise ValueError(f"sequence length {l} exceeds max_sequence_length={c.max_sequence_length}")
        if positions is None:
            positions = torch.arange(l, device=input_ids.device).expand(b, l)
        valid = None if attention_mask is None else attention_mask.to(torch.bool)
        cos, sin = rope_cos_sin(positions, c.head_dim, c.rope_theta)
        x = t["wte"](input_ids)
        for block in t["blocks"]:
            x = block(x, cos, sin, valid)
        return t["ln_f"](x)

    def forward(self, input_ids: torch.Tensor, attention_mask: torch.Tensor | None = None,
                positions: torch.Tensor | None = None) -> torch.Tensor:
        """Logits fp32[B, L, V] (computed in the weights' dtype, returned as fp32)."""
        t = self.model.transformer
        hidden = self.final_hidden(input_ids, attention_mask, positions)
        head = t["wte"].weight if self.config.weight_tying else t["ff_out"].weight
        return F.linear(hidden, head).float()

    @classmethod
    def from_pretrained(cls, directory: str, dtype: torch.dtype | None = None,
                        device: str | torch.device = "cpu") -> "LLaDAModelLM":
        """Loads `config.json` and the weights (sharded or single safetensors, or pytorch_model.bin).
        Missing, unexpected (other than `video_token_merger.*`) or mis-shaped tensors raise ValueError."""
        with open(os.path.join(directory, "config.json")) as f:
            config = LLaDAConfig.from_dict(json.load(f))
        state = load_state_dict(directory)
        state = {k: v for k, v in state.items() if not k.startswith(OPTIONAL_PREFIXES)}
        with torch.device("meta"):
            model = cls(config)
        want = {k: tuple(v.shape) for k, v in model.state_dict().items()}
        problems = [f"missing {k}" for k in want if k not in state]
        problems += [f"unexpected {k}" for k in state if k not in want]
        problems += [f"{k}: shape {tuple(state[k].shape)}, config expects {s}" for k, s in want.items()
                     if k in state and tuple(state[k].shape) != s]
        if problems:
            raise ValueError(f"{directory} does not match its config.json:\n  " + "\n  ".join(problems))
        model.load_state_dict(state, strict=True, assign=True)
        if dtype is not None:
            model = model.to(dtype)
        return model.to(device).eval()


def load_state_dict(directory: str) -> dict[str, torch.Tensor]:
    """All tensors of an HF directory: model.safetensors.index.json, model.safetensors or pytorch_model.bin."""
    from safetensors.torch import load_file

    index = os.path.join(directory, "model.safetensors.index.json")
    if os.path.exists(index):
        with open(index) as f:
            files = sorted(set(json.load(f)["weight_map"].values()))
        state: dict[str, torch.Tensor] = {}
        for name in files:
            state.update(load_file(os.path.join(directory, name)))
        return state
    if os.path.exists(os.path.join(directory, "model.safetensors")):
        return load_file(os.path.join(directory, "model.safetensors"))
    if os.path.exists(os.path.join(directory, "pytorch_model.bin")):
        return torch.load(os.path.join(directory, "pytorch_model.bin"), map_location="cpu", weights_only=True)
    raise FileNotFoundError(f"no model.safetensors(.index.json) or pytorch_model.bin in {directory}")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m dynin_jax.convert.torch_reference",
                                description="Run an exported checkpoint in PyTorch: top-5 ids per position.")
    p.add_argument("directory")
    p.add_argument("--ids", required=True, help="comma-separated token ids")
    args = p.parse_args(argv)
    if not os.path.isfile(os.path.join(args.directory, "config.json")):
        p.error(f"{args.directory}: no config.json (expected a directory written by dynin_jax.convert.to_torch)")
    try:
        ids = [int(i) for i in args.ids.split(",")]
    except ValueError:
        p.error(f"--ids {args.ids!r}: expected comma-separated integer token ids")
    model = LLaDAModelLM.from_pretrained(args.directory)
    ids = torch.tensor([ids])
    with torch.no_grad():
        logits = model(ids)
    for pos, row in enumerate(logits[0]):
        print(pos, row.topk(5).indices.tolist())


if __name__ == "__main__":
    main()
