"""Export a trainer checkpoint to a Hugging Face LLaDA-style directory.

    python -m dynin_jax.convert.to_torch runs/tiny/checkpoints hf/tiny --dtype fp32
    python -m dynin_jax.convert.to_torch runs/stage1/checkpoints hf/stage1 --step 21800 --shard-size 5GB

Output (written to a temporary directory beside it, `.OUT_DIR.tmp-<pid>-<random>`, and renamed when complete):
  config.json                      LLaDA fields + `dynin_jax` section (token space, model config)
  model-0000k-of-0000n.safetensors upstream keys, [out, in] layout, untied head
  model.safetensors.index.json     metadata.total_size + weight_map
  token_space.json, action_stats.json, train_config.json, metadata.json {"global_step"}
  tokenizer.json (+ tokenizer_config.json, special_tokens_map.json) when the run used one

Tensors stream chunk by chunk: each stacked leaf is read one storage chunk at a time (Orbax caps
chunks at 2 GiB), the chunk's layers are transposed, cast and written in place into shard files
created up front with their final headers. Peak host memory ~ 2 chunks + one layer's piece, not the
model and not a shard (measured: benchmarks/convert_memory.py).
Run it with `python -m dynin_jax.convert.torch_reference OUT_DIR` (PyTorch, no JAX).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import sys
from typing import Any

import ml_dtypes
import numpy as np

from dynin_jax.convert import hf_config, keymap, orbax_io, weights_io
from dynin_jax.convert.errors import ConversionError
from dynin_jax.io.config import error_line
from dynin_jax.io.files import atomic_dir

log = logging.getLogger("dynin_jax.convert")
EXPORT_DTYPES = {"bf16": np.dtype(ml_dtypes.bfloat16), "fp32": np.dtype(np.float32)}
TOKENIZER_FILES = ("tokenizer.json", "tokenizer_config.json", "special_tokens_map.json")


def _write_json(directory: str, name: str, obj: Any) -> None:
    with open(os.path.join(directory, name), "w") as f:
        json.dump(obj, f, indent=2, sort_keys=True)


def tokenizer_files(meta: dict[str, Any]) -> tuple[list[tuple[str, str]], str | None]:
    """([(source file, name in the export)], warning) for the text tokenizer of the train config."""
    path = ((meta.get("config") or {}).get("data") or {}).get("text_tokenizer", "byte")
    if not path or path == "byte":
        return [], None
    if not os.path.isfile(path):
        return [], f"the checkpoint's data.text_tokenizer {path!r} does not exist here; no tokenizer exported"
    folder = os.path.dirname(os.path.abspath(path))
    files = [(os.path.abspath(path), TOKENIZER_FILES[0])]
    files += [(os.path.join(folder, n), n) for n in TOKENIZER_FILES[1:] if os.path.isfile(os.path.join(folder, n))]
    return files, None


def _write_piece(writer, spec: keymap.TensorSpec, region: tuple[slice, ...], piece: np.ndarray) -> None:
    start = tuple(r.start for r in region)
    if spec.transposed:  # our [in, out] block -> the [out, in] block of the upstream tensor
        writer.write_block(spec.key, start[::-1], piece.T)
    else:
        writer.write_block(spec.key, start, piece)


def stream_tensors(reader: orbax_io.ParamReader, specs: list[keymap.TensorSpec], writer) -> None:
    """Reads each leaf chunk by chunk and writes every layer's part of the chunk in place."""
    by_leaf: dict[str, dict[int | None, keymap.TensorSpec]] = {}
    for s in specs:
        by_leaf.setdefault(s.path, {})[s.layer] = s
    for path, layer_specs in by_leaf.items():
        for region, values in reader.chunks(path):
            if None in layer_specs:
                _write_piece(writer, layer_specs[None], region, values)
            else:
                layers, rest = region[0], region[1:]  # stacked leaf: unstack the chunk's layers
                for j, layer in enumerate(range(layers.start, layers.stop)):
                    _write_piece(writer, layer_specs[layer], rest, values[j])
            del values  # free this chunk before the next one is read


def export_checkpoint(ckpt: str, out_dir: str, *, dtype: str = "bf16", shard_size: str | int = "5GB",
                      step: int | None = None, overwrite: bool = False) -> dict[str, Any]:
    """Converts one checkpoint step (latest unless `step`) to `out_dir`. Returns a summary dict."""
    if dtype not in EXPORT_DTYPES:
        raise ValueError(f"dtype={dtype!r} must be one of {sorted(EXPORT_DTYPES)}")
    max_bytes = weights_io.parse_size(shard_size)
    out_dir = os.path.abspath(out_dir)
    if os.path.exists(out_dir) and not overwrite:
        raise ConversionError("cannot export", f"{out_dir} exists; pass --overwrite to replace it")
    directory, step = orbax_io.resolve_checkpoint(ckpt, step)
    where = os.path.join(directory, str(step))
    meta = orbax_io.read_meta(directory, step)
    cfg, space = orbax_io.configs_from_meta(meta, where)
    reader = orbax_io.ParamReader(directory, step, cfg)
    tokenizer, warning = tokenizer_files(meta)
    if warning:
        log.warning(warning)

    specs = keymap.tensor_specs(cfg)
    np_dtype = EXPORT_DTYPES[dtype]
    with atomic_dir(out_dir) as tmp:  # a failed export leaves no directory and an earlier one in place
        writer = weights_io.ShardedSafetensorsWriter(tmp, [(s.key, s.shape, np_dtype) for s in specs], max_bytes)
        try:
            stream_tensors(reader, specs, writer)
            index = writer.close()
            extra = {"source_checkpoint": where, "step": int(step)}
            _write_json(tmp, "config.json", hf_config.llada_config(
                cfg, space, torch_dtype=hf_config.TORCH_DTYPES[dtype], extra=extra))
            _write_json(tmp, "token_space.json", space.to_dict())
            _write_json(tmp, "action_stats.json", meta.get("action_stats") or {})
            _write_json(tmp, "train_config.json", meta.get("config") or {})
            _write_json(tmp, "metadata.json", {"global_step": int(step)})
            for src, name in tokenizer:
                shutil.copyfile(src, os.path.join(tmp, name))
        except BaseException:
            writer.abort()
            raise
    big = [s.key for s in specs if int(np.prod(s.shape)) * np_dtype.itemsize > max_bytes]
    if big:
        log.warning("%d tensor(s) exceed the shard size %d bytes and got a shard each: %s", len(big),
                    max_bytes, big[:3])
    return {"out_dir": out_dir, "checkpoint": where, "step": int(step), "dtype": dtype,
            "num_tensors": len(specs), "num_shards": len(writer.files),
            "total_size": index["metadata"]["total_size"], "tokenizer": [name for _, name in tokenizer]}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m dynin_jax.convert.to_torch", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("ckpt_dir", help="checkpoints directory, one step directory, or a run workdir")
    p.add_argument("out_dir", help="output Hugging Face directory (must not exist unless --overwrite)")
    p.add_argument("--dtype", choices=sorted(EXPORT_DTYPES), default="bf16",
                   help="dtype of the exported tensors (default bf16, as the upstream checkpoints)")
    p.add_argument("--shard-size", default="5GB", help="max tensor bytes per shard (default 5GB = 5e9)")
    p.add_argument("--step", type=int, default=None, help="checkpoint step (default: latest)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing OUT_DIR")
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        summary = export_checkpoint(args.ckpt_dir, args.out_dir, dtype=args.dtype, shard_size=args.shard_size,
                                    step=args.step, overwrite=args.overwrite)
    except ValueError as e:  # ConversionError and the config / tokenizer importers' ValueErrors
        print(error_line(parser.prog, e), file=sys.stderr)
        return 2
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
