"""Peak host memory (RSS) of the checkpoint converters for a preset with random weights, on CPU.

  python benchmarks/convert_memory.py                                   # small preset, a minute
  python benchmarks/convert_memory.py --preset 1b
  JAX_PLATFORMS=cpu python benchmarks/convert_memory.py --preset 8b --workdir /big/disk/conv8b
  # 8b in separate calls (each stage is one process; files stay in --workdir):
  python benchmarks/convert_memory.py --preset 8b --workdir W --stages create
  python benchmarks/convert_memory.py --preset 8b --workdir W --stages export,import
  # the import alone, from random safetensors written tensor by tensor (8b create needs ~25 GB):
  python benchmarks/convert_memory.py --preset 8b --param-dtype bfloat16 --workdir W --stages hf,import

Stages, each in its own process so its peak RSS (`ru_maxrss`) is its own:
  create  random weights (numpy, std 0.02) saved with the trainer's Checkpointer (not measured
          as a converter; printed for reference)
  hf      random weights (std 0.02, norms 1) written straight to `--workdir/hf` as `--dtype`
          safetensors shards + config.json, one row block at a time (the import's input without
          create and export; printed for reference)
  export  `to_torch.export_checkpoint` (checkpoint -> sharded safetensors); its peak follows the
          largest storage chunk (Orbax caps chunks at 2 GiB; `--chunk-mb` saves smaller ones to
          show the scaling on a small machine)
  import  `from_torch.import_checkpoint` (safetensors -> checkpoint)
One JSON line per stage: peak and baseline RSS (after imports, before work) in GB, seconds, and the
sizes that bound the streaming design: model bytes, the largest stacked leaf (what the exporter
holds) and the largest exported tensor. Disk: checkpoint + export + import; the checkpoint is
deleted after the export unless --keep (8b fp32: 32.5 GB + 16.2 GB bf16 export + 32.5 GB).
The importer builds and writes one leaf at a time, so its peak follows the largest leaf, not the
model.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
GB = 1e9


def _rss_gb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024 / GB
    return float("nan")


def _peak_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / GB


def _model_config(args):
    from dynin_jax.model.config import ModelConfig
    from dynin_jax.tokens import TokenSpace

    space = TokenSpace.by_name(args.token_space)
    return ModelConfig.preset(args.preset, space.total, param_dtype=args.param_dtype), space


def _sizes(cfg, export_itemsize: int) -> dict:
    import numpy as np

    from dynin_jax.convert import keymap, orbax_io

    shapes = orbax_io.expected_shapes(cfg)
    leaf = max(int(np.prod(s)) * d.itemsize for s, d in shapes.values())
    tensor = max(int(np.prod(s.shape)) for s in keymap.tensor_specs(cfg)) * export_itemsize
    model = sum(int(np.prod(s)) * d.itemsize for s, d in shapes.values())
    return {"model_gb": model / GB, "largest_leaf_gb": leaf / GB, "largest_export_tensor_gb": tensor / GB}


def stage_create(args) -> dict:
    import dataclasses

    import jax
    import numpy as np

    from dynin_jax import model as model_lib
    from dynin_jax.io.checkpoint import Checkpointer

    cfg, space = _model_config(args)
    base = _rss_gb()
    t = time.time()
    _, abstract = model_lib.abstract_params(cfg)
    rng = np.random.default_rng(0)

    def leaf(p, x):
        name = jax.tree_util.keystr(p)
        if "norm" in name or "ln_f" in name:
            value = np.ones(x.shape, x.dtype)
        else:
            value = (rng.standard_normal(x.shape, dtype=np.float32) * np.float32(cfg.init_std)).astype(x.dtype)
        return jax.device_put(value, jax.devices("cpu")[0])  # Orbax saves jax.Arrays with less host memory

    params = jax.tree_util.tree_map_with_path(leaf, abstract)
    meta = {"step": 1, "micro_step": 1, "config": {}, "token_space": space.to_dict(),
            "model_config": dataclasses.asdict(cfg), "action_stats": {}}
    opt_state = {"count": np.zeros((), np.int32)}
    if args.chunk_mb:  # the trainer's layout with smaller storage chunks (Orbax's own cap is 2 GiB)
        import orbax.checkpoint as ocp

        save_args = jax.tree.map(lambda _: ocp.SaveArgs(chunk_byte_size=int(args.chunk_mb * 2**20)), params)
        mngr = ocp.CheckpointManager(os.path.join(args.workdir, "ckpt"),
                                     options=ocp.CheckpointManagerOptions(create=True))
        mngr.save(1, args=ocp.args.Composite(params=ocp.args.StandardSave(params, save_args=save_args),
                                             opt_state=ocp.args.StandardSave(opt_state),
                                             meta=ocp.args.JsonSave(meta)))
        mngr.wait_until_finished()
        mngr.close()
    else:
        ck = Checkpointer(os.path.join(args.workdir, "ckpt"))
        ck.save(1, params, opt_state, meta)
        ck.close()
    return {"baseline_rss_gb": base, "seconds": time.time() - t}


def stage_hf(args) -> dict:
    """Random weights written straight to a Hugging Face directory (`--workdir/hf`), tensor by
    tensor: the import's input without the create and export stages (8b create needs ~25 GB)."""
    import ml_dtypes
    import numpy as np

    from dynin_jax.convert import hf_config, keymap, weights_io

    cfg, space = _model_config(args)
    base = _rss_gb()
    t = time.time()
    dt = np.dtype(ml_dtypes.bfloat16) if args.dtype == "bf16" else np.dtype(np.float32)
    out = os.path.join(args.workdir, "hf")
    shutil.rmtree(out, ignore_errors=True)
    os.makedirs(out)
    specs = keymap.tensor_specs(cfg)
    writer = weights_io.ShardedSafetensorsWriter(out, [(s.key, s.shape, dt) for s in specs],
                                                 weights_io.parse_size(args.shard_size))
    rng = np.random.default_rng(0)
    for s in specs:
        if len(s.shape) == 1:  # norm scales
            writer.write(s.key, np.ones(s.shape, dt))
            continue
        for lo in range(0, s.shape[0], 8192):  # row blocks bound the fp32 temporaries
            hi = min(lo + 8192, s.shape[0])
            block = rng.standard_normal((hi - lo,) + s.shape[1:], dtype=np.float32) * np.float32(cfg.init_std)
            writer.write_block(s.key, (lo,) + (0,) * (len(s.shape) - 1), block.astype(dt))
    index = writer.close()
    with open(os.path.join(out, "config.json"), "w") as f:
        json.dump(hf_config.llada_config(cfg, space, torch_dtype=hf_config.TORCH_DTYPES[args.dtype]), f)
    return {"baseline_rss_gb": base, "seconds": time.time() - t, "num_shards": len(writer.files),
            "total_size_gb": index["metadata"]["total_size"] / GB}


def stage_export(args) -> dict:
    from dynin_jax.convert import to_torch

    base = _rss_gb()
    t = time.time()
    s = to_torch.export_checkpoint(os.path.join(args.workdir, "ckpt"), os.path.join(args.workdir, "hf"),
                                   dtype=args.dtype, shard_size=args.shard_size, overwrite=True)
    return {"baseline_rss_gb": base, "seconds": time.time() - t, "num_shards": s["num_shards"],
            "total_size_gb": s["total_size"] / GB}


def stage_import(args) -> dict:
    from dynin_jax.convert import from_torch

    out = os.path.join(args.workdir, "imported")
    shutil.rmtree(out, ignore_errors=True)
    base = _rss_gb()
    t = time.time()
    from_torch.import_checkpoint(os.path.join(args.workdir, "hf"), out, param_dtype=args.param_dtype)
    return {"baseline_rss_gb": base, "seconds": time.time() - t}


STAGES = {"create": stage_create, "hf": stage_hf, "export": stage_export, "import": stage_import}


def child(args) -> None:
    sys.path.insert(0, ROOT)
    row = STAGES[args.child](args)
    cfg, _ = _model_config(args)
    row.update(stage=args.child, preset=args.preset, chunk_mb=args.chunk_mb, param_dtype=args.param_dtype, export_dtype=args.dtype,
               shard_size=args.shard_size, peak_rss_gb=_peak_gb(), **_sizes(cfg, 2 if args.dtype == "bf16" else 4))
    print(json.dumps(row), flush=True)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="small")
    p.add_argument("--token-space", default="dynin_omni")
    p.add_argument("--param-dtype", default="float32", help="stored param dtype of the checkpoint")
    p.add_argument("--dtype", default="bf16", choices=("bf16", "fp32"), help="export dtype")
    p.add_argument("--shard-size", default="5GB")
    p.add_argument("--workdir", default=None, help="default: a temporary directory (removed at the end)")
    p.add_argument("--stages", default="create,export,import")
    p.add_argument("--keep", action="store_true", help="keep the checkpoint after the export")
    p.add_argument("--chunk-mb", type=float, default=0, help="create: storage chunk cap in MiB (default: "
                   "the trainer's Checkpointer, i.e. Orbax's 2 GiB cap)")
    p.add_argument("--child", choices=sorted(STAGES), help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        child(args)
        return
    temp = args.workdir is None
    args.workdir = args.workdir or tempfile.mkdtemp(prefix="convert_memory_")
    env = dict(os.environ, JAX_PLATFORMS=os.environ.get("JAX_PLATFORMS", "cpu"))
    try:
        for stage in args.stages.split(","):
            cmd = [sys.executable, os.path.abspath(__file__), "--child", stage, "--preset", args.preset,
                   "--token-space", args.token_space, "--param-dtype", args.param_dtype, "--dtype", args.dtype,
                   "--shard-size", args.shard_size, "--workdir", args.workdir, "--chunk-mb", str(args.chunk_mb)]
            out = subprocess.run(cmd, env=env, capture_output=True, text=True)
            if out.returncode:
                print(json.dumps({"stage": stage, "error": out.stderr[-2000:]}), flush=True)
                sys.exit(1)
            print(out.stdout.strip().splitlines()[-1], flush=True)
            if stage == "export" and not args.keep:
                shutil.rmtree(os.path.join(args.workdir, "ckpt"), ignore_errors=True)
    finally:
        if temp:
            shutil.rmtree(args.workdir, ignore_errors=True)


if __name__ == "__main__":
    main()
