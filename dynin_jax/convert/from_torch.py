"""Import a Hugging Face LLaDA / Dynin-Omni directory (or one we exported) as a trainer checkpoint.

    python -m dynin_jax.convert.from_torch hf/LLaDA-8B-Instruct ckpt/llada --preset 8b
    python -m dynin_jax.convert.from_torch hf/Dynin-Omni ckpt/omni --token-space dynin_omni
    python train.py --config configs/stage1_oxe.py --workdir runs/stage1 \
        --config.run.init_weights_from=ckpt/omni
    python -m dynin_jax.convert.from_torch hf/magvitv2 ckpt/magvitv2 --component vision

Reads `config.json` and sharded safetensors (`model.safetensors.index.json`), one
`model.safetensors`, or `pytorch_model.bin` (needs torch). All keys and shapes are checked before
anything is loaded: missing, unexpected or mis-shaped tensors and unsupported config settings stop
with one error listing them all; known optional extras (`video_token_merger.*`) are reported and
skipped. A source vocabulary of 126464 (plain LLaDA), 134656 (MMaDA) or 138752 (Dynin-Omni) rows
is grown to the token space (139520) by `rows.append_token_rows` in both `wte` and the head
(SPEC §2). Output: step `--step` (default 0) with items `params` and `meta` (no optimizer state).
The import streams: each params leaf is built from its source tensors and written before the next
one is built (`orbax_io.write_checkpoint`), so host memory follows the largest leaf (8b bf16: one
3.2 GB stacked kernel), not the model; a failed import leaves no step behind.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import importlib
import json
import logging
import os
import sys
from typing import Any, Callable

import jax
import numpy as np

from dynin_jax.convert import hf_config, keymap, orbax_io, rows, weights_io
from dynin_jax.convert.errors import ConversionError
from dynin_jax.io.config import error_line
from dynin_jax.model.config import DTYPES, PRESETS, ModelConfig
from dynin_jax.model.layers import LAYER_PARAMS
from dynin_jax.tokens import TokenSpace

log = logging.getLogger("dynin_jax.convert")
_SHAPE_FIELDS = ("d_model", "n_layers", "n_heads", "head_dim", "mlp_hidden")
_NUMERIC_FIELDS = ("rope_theta", "rms_eps", "max_seq_len")
_ROW_BLOCK = 8192


def _read_config(hf_dir: str) -> dict[str, Any]:
    path = os.path.join(hf_dir, "config.json")
    if not os.path.exists(path):
        return {}
    return weights_io.read_json(path, "model config")


def resolve_space(config: dict[str, Any], token_space: str | None) -> TokenSpace:
    """--token-space, else the exported `dynin_jax.token_space`, else `dynin_omni`."""
    saved = (config.get("dynin_jax") or {}).get("token_space")
    saved_space = TokenSpace.from_dict(saved) if saved else None
    if token_space is None:
        return saved_space or TokenSpace.dynin_omni()
    space = TokenSpace.by_name(token_space)
    if saved_space is not None and saved_space != space:
        raise ConversionError("token space conflict", f"config.json's dynin_jax.token_space is "
                              f"{saved_space.name!r} ({saved_space.total} ids), --token-space is {token_space!r} "
                              f"({space.total} ids)")
    return space


def resolve_model_config(config: dict[str, Any], space: TokenSpace, preset: str | None,
                         param_dtype: str) -> ModelConfig:
    """Sizes from --preset (checked against config.json) or from config.json; numerics
    (rope_theta, rms_eps, max_seq_len) always from config.json when it has them."""
    saved = (config.get("dynin_jax") or {}).get("model_config")
    problems: list[str] = []
    if saved:
        base = ModelConfig(**{**saved, "param_dtype": param_dtype})
        sizes = {k: getattr(base, k) for k in _SHAPE_FIELDS + _NUMERIC_FIELDS}
    elif config:
        problems += hf_config.unsupported_settings(config)
        sizes, p = hf_config.sizes_from_llada(config)
        problems += p
        base = None
    elif preset is None:
        raise ConversionError("cannot import", "no config.json; pass --preset to give the model sizes")
    else:
        sizes, base = {}, None
    if problems:
        raise ConversionError("config.json is not a supported LLaDA backbone", problems)
    if preset is not None:
        cfg = ModelConfig.preset(preset, space.total, param_dtype=param_dtype,
                                 **{k: sizes[k] for k in _NUMERIC_FIELDS if k in sizes})
        mismatch = hf_config.size_mismatches({k: sizes[k] for k in _SHAPE_FIELDS if k in sizes}, cfg,
                                             f"--preset {preset}")
        if mismatch:
            raise ConversionError("config.json does not match the preset", mismatch)
        return cfg
    if base is not None:
        return base.replace(vocab_size=space.total)
    return ModelConfig(vocab_size=space.total, param_dtype=param_dtype, **sizes)


def check_tensors(src: weights_io.WeightSource, cfg: ModelConfig, space: TokenSpace, tied: bool,
                  config_rows: int | None = None) -> tuple[int, list[str]]:
    """Validates every key and shape (and config.json's `embedding_size`, when given, against the
    embedding). Returns (source vocab rows, skipped optional keys)."""
    problems = list(src.problems)
    entries = {keymap.normalize_key(k): v for k, v in src.entries.items()}
    wte = entries.get(keymap.WTE)
    v_src = wte[1][0] if wte is not None and len(wte[1]) == 2 else cfg.vocab_size
    if config_rows is not None and wte is not None and config_rows != v_src:
        problems.append(f"config.json embedding_size={config_rows} but {keymap.WTE} has {v_src} rows")
    accepted = rows.accepted_source_vocabs(space)
    if v_src not in accepted:
        problems.append(f"{keymap.WTE} has {v_src} rows; expected one of " +
                        ", ".join(f"{n} ({what})" for n, what in sorted(accepted.items())))
    want = {s.key: s.shape for s in keymap.tensor_specs(cfg, v_src) if not (tied and s.key == keymap.HEAD)}
    skipped = sorted(k for k in entries if k not in want and keymap.is_optional_extra(k))
    problems += [f"missing {k} {s}" for k, s in want.items() if k not in entries]
    problems += [f"unexpected {k} {entries[k][1]}" for k in entries if k not in want and k not in skipped]
    problems += [f"{k}: shape {entries[k][1]}, expected {s}" for k, s in want.items()
                 if k in entries and entries[k][1] != s]
    problems += [f"{k}: dtype {entries[k][2]} is not a float type" for k in want
                 if k in entries and entries[k][2] not in weights_io.DTYPES]
    if problems:
        raise ConversionError(f"cannot import {src.directory} ({len(problems)} problem(s))", problems)
    return v_src, skipped


def leaf_builders(src: weights_io.WeightSource, cfg: ModelConfig, space: TokenSpace, v_src: int, *,
                  tied: bool, seed: int, noise_scale: float) -> dict[str, Callable[[], np.ndarray]]:
    """param path -> function that returns that leaf in the model's layout and param dtype (rows
    appended to `space.total`).

    A call reads only its own source tensors (the embedding and head rows block by block) into
    one freshly allocated array, so a caller that builds, writes and drops leaves in turn holds
    one leaf plus one source tensor.
    """
    dt = np.dtype(DTYPES[cfg.param_dtype])
    raw = {keymap.normalize_key(k): k for k in src.entries}
    shapes = keymap.layer_torch_shapes(cfg)

    def stacked(name: str) -> np.ndarray:  # [L, in, out] kernels, [L, D] norm scales
        t_shape = shapes[name]
        out = np.empty((cfg.n_layers,) + t_shape[::-1], dt)
        for i in range(cfg.n_layers):
            w = src.get(raw[keymap.layer_key(name, i)])
            out[i] = w.T if len(t_shape) == 2 else w
        return out

    def vocab_rows(key: str, stream: int, kernel: bool) -> np.ndarray:  # wte [V, D] or head [D, V]
        out = np.empty((cfg.d_model, space.total) if kernel else (space.total, cfg.d_model), dt)
        rows_view = out.T if kernel else out
        for lo in range(0, v_src, _ROW_BLOCK):
            hi = min(lo + _ROW_BLOCK, v_src)
            rows_view[lo:hi] = src.get_rows(raw[key], lo, hi)
        if v_src < space.total:
            rows.fill_new_rows(rows_view, v_src, seed=seed, stream=stream, noise_scale=noise_scale)
        return out

    builders = {keymap.LAYER_PATHS[name]: functools.partial(stacked, name) for name in LAYER_PARAMS}
    builders["ln_f/scale"] = lambda: np.asarray(src.get(raw[keymap.LN_F]), dt)
    builders["wte/embedding"] = functools.partial(vocab_rows, keymap.WTE, 0, False)
    builders["head/kernel"] = functools.partial(vocab_rows, keymap.WTE if tied else keymap.HEAD, 1, True)
    return builders


def load_params(src: weights_io.WeightSource, cfg: ModelConfig, space: TokenSpace, v_src: int, *,
                tied: bool, seed: int, noise_scale: float) -> dict[str, np.ndarray]:
    """Every leaf of `leaf_builders` in memory at once (the whole model; the import streams)."""
    return {k: build() for k, build in leaf_builders(src, cfg, space, v_src, tied=tied, seed=seed,
                                                     noise_scale=noise_scale).items()}


def _import_vision(hf_dir: str, out: str) -> dict[str, Any]:
    try:
        magvit_import = importlib.import_module("dynin_jax.tokenizers.vision.magvit_import")
    except ModuleNotFoundError as e:
        raise ConversionError("--component vision is unavailable",
                              "dynin_jax.tokenizers.vision.magvit_import is not installed in this tree") from e
    return magvit_import.import_magvit(hf_dir, out)


def import_checkpoint(hf_dir: str, out_ckpt: str, *, token_space: str | None = None, preset: str | None = None,
                      param_dtype: str = "float32", step: int = 0, seed: int = 0,
                      noise_scale: float = rows.NOISE_SCALE) -> dict[str, Any]:
    """Converts `hf_dir` into step `step` of the checkpoint directory `out_ckpt`. Returns a summary."""
    hf_dir = os.path.abspath(hf_dir)
    if not os.path.isdir(hf_dir):
        raise ConversionError("cannot import", f"{hf_dir} is not a directory")
    if param_dtype not in DTYPES:
        raise ValueError(f"param_dtype={param_dtype!r} must be one of {sorted(DTYPES)}")
    config = _read_config(hf_dir)
    space = resolve_space(config, token_space)
    cfg = resolve_model_config(config, space, preset, param_dtype)
    tied = bool(config.get("weight_tying", False))
    src = weights_io.WeightSource(hf_dir)
    try:
        v_src, skipped = check_tensors(src, cfg, space, tied, config.get("embedding_size"))
        if skipped:
            log.warning("skipping %d optional tensor(s) the backbone does not use: %s", len(skipped),
                        sorted({k.split(".")[0] + ".*" for k in skipped}))
        meta = {"step": int(step), "micro_step": 0, "config": _optional_json(hf_dir, "train_config.json"),
                "token_space": space.to_dict(), "model_config": dataclasses.asdict(cfg),
                "action_stats": _optional_json(hf_dir, "action_stats.json"),
                "import": {"source": hf_dir, "files": src.files, "source_vocab": int(v_src),
                           "appended_rows": [int(v_src), space.total], "noise_scale": float(noise_scale),
                           "seed": int(seed), "weight_tying": tied, "skipped": skipped,
                           "tokenizer": (os.path.join(hf_dir, "tokenizer.json")
                                         if os.path.exists(os.path.join(hf_dir, "tokenizer.json")) else None)},
                "versions": {"jax": jax.__version__}}
        builders = leaf_builders(src, cfg, space, v_src, tied=tied, seed=seed, noise_scale=noise_scale)
        where = orbax_io.write_checkpoint(out_ckpt, step, cfg, builders, meta)
    finally:
        src.close()
    num_params = int(sum(np.prod(s) for s, _ in orbax_io.expected_shapes(cfg).values()))
    return {"out": where, "step": int(step), "source_vocab": int(v_src), "vocab": space.total,
            "appended_rows": space.total - int(v_src), "skipped": skipped, "param_dtype": cfg.param_dtype,
            "num_params": num_params}


def _optional_json(hf_dir: str, name: str) -> dict:
    path = os.path.join(hf_dir, name)
    return weights_io.read_json(path, name) if os.path.exists(path) else {}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m dynin_jax.convert.from_torch", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("hf_dir", help="Hugging Face directory (config.json + safetensors or pytorch_model.bin)")
    p.add_argument("out_ckpt", help="output checkpoint directory (use it as run.init_weights_from)")
    p.add_argument("--component", choices=("backbone", "vision"), default="backbone",
                   help="backbone (LLaDA / Dynin-Omni) or vision (MAGViT-v2 tokenizer)")
    p.add_argument("--token-space", default=None, help="token space name (default: the exported one, "
                   "else dynin_omni)")
    p.add_argument("--preset", choices=PRESETS, default=None, help="model size preset to check against "
                   "(default: sizes from config.json)")
    p.add_argument("--param-dtype", choices=sorted(DTYPES), default="float32", help="stored param dtype")
    p.add_argument("--step", type=int, default=0, help="step number of the written checkpoint")
    p.add_argument("--seed", type=int, default=0, help="seed of the appended rows' noise")
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        if args.component == "vision":
            summary = _import_vision(args.hf_dir, args.out_ckpt)
        else:
            summary = import_checkpoint(args.hf_dir, args.out_ckpt, token_space=args.token_space,
                                        preset=args.preset, param_dtype=args.param_dtype, step=args.step,
                                        seed=args.seed)
    except ValueError as e:  # ConversionError and the config / tokenizer importers' ValueErrors
        print(error_line(parser.prog, e), file=sys.stderr)
        return 2
    print(json.dumps(summary, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
