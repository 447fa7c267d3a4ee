"""Import upstream PyTorch MAGViT-v2 weights (Show-o / MMaDA / Dynin-Omni `MAGVITv2`).

    python -c "from dynin_jax.tokenizers.vision.magvit_import import import_magvit; \
               import_magvit('hf/magvitv2', 'ckpt/magvitv2')"

Input: a diffusers-style directory (`config.json` + `pytorch_model.bin` or `*.safetensors`) or one
weights file. Output: a tokenizer checkpoint `load_tokenizer(out_dir)` reads. The key map below is
written out module by module after the upstream tree (upstream_architecture.md §5); convs go
OIHW -> HWIO, GroupNorm weight -> scale. The LFQ buffers (`quantize.embedding`, `quantize.power_vals`)
carry no learned values: they are checked to be the MSB-first codebook, not stored. Missing,
unexpected or mis-shaped keys raise `MagvitImportError` listing them. torch is needed only for
`.bin` files (imported lazily).
"""

from __future__ import annotations

import glob
import json
import logging
import os
from typing import Any

import jax
import numpy as np
from safetensors.numpy import load_file

from dynin_jax.tokenizers.vision import lfq
from dynin_jax.tokenizers.vision.checkpoint_io import save_params_checkpoint
from dynin_jax.tokenizers.vision.magvit import abstract_params
from dynin_jax.tokenizers.vision.magvit_config import MagvitConfig
from dynin_jax.tokens import TokenSpace

log = logging.getLogger(__name__)

CONV, VEC, EMBEDDING, POWER_VALS = "conv", "vec", "embedding", "power_vals"
SAFETENSORS_NAMES = ("pytorch_model.safetensors", "model.safetensors", "diffusion_pytorch_model.safetensors")
BIN_NAMES = ("pytorch_model.bin", "diffusion_pytorch_model.bin")


class MagvitImportError(ValueError):
    """The upstream state dict does not match the expected MAGViT-v2 layout."""


# ---- the key map ----------------------------------------------------------------------------------
KeyMap = dict[str, tuple[tuple[str, ...], str]]  # torch key -> (param path, transform)


def _conv(m: KeyMap, tkey: str, path: tuple[str, ...]) -> None:
    m[f"{tkey}.weight"] = (path + ("kernel",), CONV)
    m[f"{tkey}.bias"] = (path + ("bias",), VEC)


def _norm(m: KeyMap, tkey: str, path: tuple[str, ...]) -> None:
    m[f"{tkey}.weight"] = (path + ("scale",), VEC)
    m[f"{tkey}.bias"] = (path + ("bias",), VEC)


def _resnet_block(m: KeyMap, tkey: str, path: tuple[str, ...], cin: int, cout: int) -> None:
    for name, add in (("norm1", _norm), ("conv1", _conv), ("norm2", _norm), ("conv2", _conv)):
        add(m, f"{tkey}.{name}", path + (name,))
    if cin != cout:
        _conv(m, f"{tkey}.nin_shortcut", path + ("nin_shortcut",))


def _attn_block(m: KeyMap, tkey: str, path: tuple[str, ...]) -> None:
    _norm(m, f"{tkey}.norm", path + ("norm",))
    for name in ("q", "k", "v", "proj_out"):
        _conv(m, f"{tkey}.{name}", path + (name,))


def _mid(m: KeyMap, part: str, c: int) -> None:
    _resnet_block(m, f"{part}.mid.block_1", (part, "mid", "block_1"), c, c)
    _attn_block(m, f"{part}.mid.attn_1", (part, "mid", "attn_1"))
    _resnet_block(m, f"{part}.mid.block_2", (part, "mid", "block_2"), c, c)


def torch_key_map(cfg: MagvitConfig) -> KeyMap:
    """Every upstream state-dict key of a MAGViT-v2 with these sizes -> (param path, transform)."""
    m: KeyMap = {}
    ch, n = cfg.ch, len(cfg.ch_mult)
    # encoder: conv_in, down.{l}.block.{b}, down.{l}.downsample.conv (l < n-1), mid, norm_out, conv_out, quant_conv
    _conv(m, "encoder.conv_in", ("encoder", "conv_in"))
    block_in = ch
    for lvl in range(n):
        block_out = ch * cfg.ch_mult[lvl]
        for b in range(cfg.num_res_blocks[lvl]):
            _resnet_block(m, f"encoder.down.{lvl}.block.{b}", ("encoder", "down", str(lvl), "block", str(b)),
                          block_in, block_out)
            block_in = block_out
        if lvl != n - 1:
            _conv(m, f"encoder.down.{lvl}.downsample.conv", ("encoder", "down", str(lvl), "downsample", "conv"))
    _mid(m, "encoder", block_in)
    _norm(m, "encoder.norm_out", ("encoder", "norm_out"))
    _conv(m, "encoder.conv_out", ("encoder", "conv_out"))
    _conv(m, "encoder.quant_conv", ("encoder", "quant_conv"))
    # decoder: post_quant_conv, conv_in, mid, up.{l}.block.{b} (l from n-1 down to 0),
    # up.{l}.upsample.conv (l > 0), norm_out, conv_out
    _conv(m, "decoder.post_quant_conv", ("decoder", "post_quant_conv"))
    _conv(m, "decoder.conv_in", ("decoder", "conv_in"))
    block_in = ch * cfg.dec_ch_mult[-1]
    _mid(m, "decoder", block_in)
    for lvl in reversed(range(n)):
        block_out = ch * cfg.dec_ch_mult[lvl]
        for b in range(cfg.dec_num_res_blocks[lvl]):
            _resnet_block(m, f"decoder.up.{lvl}.block.{b}", ("decoder", "up", str(lvl), "block", str(b)),
                          block_in, block_out)
            block_in = block_out
        if lvl != 0:
            _conv(m, f"decoder.up.{lvl}.upsample.conv", ("decoder", "up", str(lvl), "upsample", "conv"))
    _norm(m, "decoder.norm_out", ("decoder", "norm_out"))
    _conv(m, "decoder.conv_out", ("decoder", "conv_out"))
    m["quantize.embedding"] = ((), EMBEDDING)
    m["quantize.power_vals"] = ((), POWER_VALS)
    return m


# ---- reading torch files --------------------------------------------------------------------------
def _to_numpy(t) -> np.ndarray:
    if isinstance(t, np.ndarray):
        return t
    if t.is_floating_point():
        t = t.float()
    return t.detach().cpu().numpy()


def _import_torch(what: str):
    try:
        import torch
    except ImportError as e:
        raise MagvitImportError(f"{what} needs torch (the optional `torch` extra: "
                                "pip install 'dynin-jax[torch]'); or convert it to .safetensors") from e
    return torch


def _load_safetensors(path: str) -> dict[str, np.ndarray]:
    try:
        return load_file(path)
    except (TypeError, ValueError):  # bf16 has no numpy dtype: read through torch
        from safetensors.torch import load_file as load_torch_file
        _import_torch(f"{path} (bfloat16 tensors)")
        return {k: _to_numpy(v) for k, v in load_torch_file(path).items()}


def _load_bin(path: str) -> dict[str, np.ndarray]:
    torch = _import_torch(path)
    state = torch.load(path, map_location="cpu", weights_only=True)
    if isinstance(state, dict) and "state_dict" in state and isinstance(state["state_dict"], dict):
        state = state["state_dict"]
    if not isinstance(state, dict):
        raise MagvitImportError(f"{path} holds a {type(state).__name__}, expected a state dict")
    return {k: _to_numpy(v) for k, v in state.items()}


def find_weights_file(path: str) -> str:
    """A weights file, or the one inside a diffusers-style directory."""
    if os.path.isfile(path):
        return path
    if not os.path.isdir(path):
        raise MagvitImportError(f"MAGViT-v2 weights path {path} does not exist")
    for name in SAFETENSORS_NAMES + BIN_NAMES:
        if os.path.isfile(os.path.join(path, name)):
            return os.path.join(path, name)
    found = sorted(glob.glob(os.path.join(path, "*.safetensors")) + glob.glob(os.path.join(path, "*.bin")))
    if len(found) == 1:
        return found[0]
    raise MagvitImportError(f"no unique weights file in {path} (looked for {SAFETENSORS_NAMES + BIN_NAMES}, "
                            f"then one *.safetensors/*.bin); directory holds {sorted(os.listdir(path))}")


def load_torch_state(path: str) -> dict[str, np.ndarray]:
    """Upstream state dict as numpy arrays (floats as float32) from a file or an HF-style directory."""
    f = find_weights_file(path)
    state = _load_safetensors(f) if f.endswith(".safetensors") else _load_bin(f)
    return {k: (v.astype(np.float32) if np.issubdtype(v.dtype, np.floating) else v) for k, v in state.items()}


# ---- state dict -> params -------------------------------------------------------------------------
def _levels(state, prefix: str) -> list[int]:
    lv = sorted({int(k[len(prefix):].split(".")[0]) for k in state if k.startswith(prefix)})
    if lv != list(range(len(lv))) or not lv:
        raise MagvitImportError(f"state dict has levels {lv} under {prefix!r}; expected 0..n-1")
    return lv


def _count_blocks(state, prefix: str) -> int:
    return len({k[len(prefix):].split(".")[0] for k in state if k.startswith(prefix)})


def infer_config(state: dict[str, np.ndarray], **overrides) -> MagvitConfig:
    """Sizes from the state dict's keys and shapes (upstream's config.json holds none: `MAGVITv2()`
    takes no arguments). GroupNorm groups/eps are the upstream constants unless overridden."""
    need = ["encoder.conv_in.weight", "encoder.conv_out.weight"]
    missing = [k for k in need if k not in state]
    if missing:
        raise MagvitImportError(f"cannot infer the MAGViT-v2 sizes: missing keys {missing}")
    ch, in_ch = state["encoder.conv_in.weight"].shape[:2]
    enc_lv, dec_lv = _levels(state, "encoder.down."), _levels(state, "decoder.up.")
    if len(enc_lv) != len(dec_lv):
        raise MagvitImportError(f"encoder has {len(enc_lv)} levels, decoder {len(dec_lv)}")

    def width(key):
        if key not in state:
            raise MagvitImportError(f"cannot infer the MAGViT-v2 sizes: missing key {key}")
        return state[key].shape[0] // ch

    kw = dict(ch=int(ch), in_channels=int(in_ch), z_channels=int(state["encoder.conv_out.weight"].shape[0]),
              ch_mult=tuple(width(f"encoder.down.{lvl}.block.0.conv1.weight") for lvl in enc_lv),
              num_res_blocks=tuple(_count_blocks(state, f"encoder.down.{lvl}.block.") for lvl in enc_lv),
              dec_ch_mult=tuple(width(f"decoder.up.{lvl}.block.0.conv1.weight") for lvl in dec_lv),
              dec_num_res_blocks=tuple(_count_blocks(state, f"decoder.up.{lvl}.block.") for lvl in dec_lv))
    kw.update(overrides)
    return MagvitConfig(**kw)


def _list(keys, limit: int = 20) -> str:
    keys = sorted(keys)
    more = f" ... and {len(keys) - limit} more" if len(keys) > limit else ""
    return ", ".join(keys[:limit]) + more


def convert_state(state: dict[str, np.ndarray], cfg: MagvitConfig) -> dict:
    """Upstream state dict -> params tree of `init_params(cfg, .)` (float32 numpy leaves)."""
    kmap = torch_key_map(cfg)
    missing, unexpected = set(kmap) - set(state), set(state) - set(kmap)
    if missing or unexpected:
        raise MagvitImportError(
            f"MAGViT-v2 state dict does not match the key map for {cfg}:\n"
            f"  missing ({len(missing)}): {_list(missing)}\n  unexpected ({len(unexpected)}): {_list(unexpected)}")
    expected = {tuple(getattr(k, "key", k) for k in path): x.shape
                for path, x in jax.tree_util.tree_leaves_with_path(abstract_params(cfg))}
    params: dict = {}
    bad = []
    for tkey, (path, kind) in kmap.items():
        v = np.asarray(state[tkey])
        if kind in (EMBEDDING, POWER_VALS):
            want = lfq.codebook(cfg.bits) if kind == EMBEDDING else lfq.power_vals(cfg.bits)
            if v.shape != want.shape or not np.array_equal(v.astype(np.float64), want.astype(np.float64)):
                bad.append(f"{tkey}: not the {cfg.bits}-bit MSB-first LFQ buffer (shape {list(v.shape)})")
            continue
        if kind == CONV:
            if v.ndim != 4:
                bad.append(f"{tkey}: conv weight of rank {v.ndim}, expected OIHW")
                continue
            v = v.transpose(2, 3, 1, 0)  # OIHW -> HWIO
        if v.shape != expected[path]:
            bad.append(f"{tkey} -> {'/'.join(path)}: shape {list(v.shape)}, expected {list(expected[path])}")
            continue
        node = params
        for p in path[:-1]:
            node = node.setdefault(p, {})
        node[path[-1]] = np.ascontiguousarray(v, dtype=np.float32)
    if bad:
        raise MagvitImportError("MAGViT-v2 state dict has mismatched tensors:\n  " + "\n  ".join(bad))
    return params


def import_magvit(hf_dir: str, out_dir: str, *, cfg: MagvitConfig | None = None, space=None) -> dict[str, Any]:
    """Convert upstream weights in `hf_dir` into a tokenizer checkpoint in `out_dir` (step 0).

    `cfg` defaults to the sizes inferred from the weights (the upstream model gives
    `MagvitConfig.upstream()`); `space` (a TokenSpace, stored with the checkpoint) defaults to
    `TokenSpace.dynin_omni()`. Returns the checkpoint meta.
    """
    weights = find_weights_file(hf_dir)
    state = load_torch_state(weights)
    cfg = cfg or infer_config(state)
    params = convert_state(state, cfg)
    space = space or TokenSpace.dynin_omni()
    upstream_cfg = {}
    cfg_path = os.path.join(hf_dir, "config.json") if os.path.isdir(hf_dir) else None
    if cfg_path and os.path.isfile(cfg_path):
        with open(cfg_path) as f:
            upstream_cfg = json.load(f)
    meta = {"source": {"type": "upstream_torch", "weights": os.path.abspath(weights),
                       "upstream_config": upstream_cfg}}
    meta = save_params_checkpoint(out_dir, 0, params, cfg, space, meta)
    log.info("imported MAGViT-v2 %s -> %s (%s)", weights, out_dir, cfg)
    return meta
