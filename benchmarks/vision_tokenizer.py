r"""Vision tokenizer benchmarks (issue 4); prints one JSON object per line.

  throughput  full MAGViT-v2 (upstream sizes, random weights): encode, decode and encode+decode
              images/s at --resolution (256 -> 256 tokens)
  train       small LFQ tokenizer trained for --train_minutes on generated scenes (--downsample 8
              and/or 16 at --train_size): held-out PSNR / SSIM, codebook usage and perplexity

CPU smoke (defaults, a few minutes):
  python benchmarks/vision_tokenizer.py
GPU (one H100; each command stays under 10 minutes):
  python benchmarks/vision_tokenizer.py --part throughput --resolution 256 --batch 32 --dtype bfloat16
  python benchmarks/vision_tokenizer.py --part train --downsample 8 --train_size 128 --train_batch 64 \
      --ch 64 --num_res_blocks 2 --train_minutes 7 --dtype bfloat16 --workdir /tmp/tok
  python benchmarks/vision_tokenizer.py --part train --downsample 16 --train_size 128 --train_batch 64 \
      --ch 64 --num_res_blocks 2 --train_minutes 7 --dtype bfloat16 --workdir /tmp/tok
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402


def _emit(**row):
    row.update(device=jax.devices()[0].device_kind, backend=jax.default_backend(), jax=jax.__version__)
    print(json.dumps(row), flush=True)


def _time(fn, iters: int) -> float:
    jax.block_until_ready(fn())  # compile + warm-up
    t = time.perf_counter()
    for _ in range(iters):
        out = fn()
    jax.block_until_ready(out)
    return (time.perf_counter() - t) / iters


def throughput(args):
    from dynin_jax.tokenizers.vision import magvit
    from dynin_jax.tokenizers.vision.magvit_config import MagvitConfig

    cfg = MagvitConfig.upstream(dtype=args.dtype)
    params = jax.device_put(magvit.init_params(cfg, jax.random.key(0)))
    rng = np.random.default_rng(0)
    images = jnp.asarray(rng.integers(0, 256, (args.batch, args.resolution, args.resolution, 3), np.uint8))
    ids = magvit.encode(params, images, cfg)
    common = dict(bench="magvit_full_throughput", resolution=args.resolution, batch=args.batch,
                  dtype=args.dtype, tokens_per_image=int(ids.shape[1]),
                  params_m=round(magvit.count_params(params) / 1e6, 2))
    for op, fn in (("encode", lambda: magvit.encode(params, images, cfg)),
                   ("decode", lambda: magvit.decode(params, ids, cfg)),
                   ("encode+decode", lambda: magvit.reconstruct(params, images, cfg)[0])):
        dt = _time(fn, args.iters)
        _emit(op=op, images_per_s=round(args.batch / dt, 2), ms_per_batch=round(1e3 * dt, 2), **common)


def _train_config(args, downsample: int, total_steps: int, time_limit_s: float):
    import importlib.util
    spec = importlib.util.spec_from_file_location(
        "tokenizer_mjx", os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "configs", "tokenizer_mjx.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    d = mod.get_config(f"downsample={downsample}").to_dict()
    d["model"].update(ch=args.ch, dtype=args.dtype, num_res_blocks=args.num_res_blocks,
                      num_groups=min(32, args.ch))
    d["data"].update(image_size=args.train_size, batch_size=args.train_batch, heldout_size=args.heldout,
                     source=args.source, frames_path=args.frames_path)
    d["optim"].update(total_steps=total_steps, warmup_steps=min(500, max(1, total_steps // 20)))
    if args.peak_lr > 0:
        d["optim"]["peak_lr"] = args.peak_lr
    d["run"].update(max_steps=total_steps, time_limit_s=time_limit_s, log_every=max(1, min(100, total_steps // 10)),
                    eval_every=10 ** 9, save_every=10 ** 9, progress=False, tensorboard=False)
    return d


def _calibrate_step_time(cfg_dict, steps: int = 20) -> tuple[float, float]:
    """(compile seconds, seconds per step) of the train step at these sizes."""
    from dynin_jax.tokenizers.vision import magvit
    from dynin_jax.train.tokenizer import trainer as lfq_trainer
    from dynin_jax.train.tokenizer.config import from_dict
    from dynin_jax.train.tokenizer.image_sources import make_image_source

    cfg = from_dict(cfg_dict)
    mcfg = cfg.magvit_config()
    tx = lfq_trainer.make_optimizer(cfg.optim)
    params = jax.device_put(magvit.init_params(mcfg, jax.random.key(0)))
    state = (params, tx.init(params), jnp.zeros((mcfg.codebook_size,), jnp.int32))
    step = lfq_trainer.make_train_step(tx, mcfg, cfg.loss)
    src = make_image_source(cfg.data.source, batch_size=cfg.data.batch_size, image_size=cfg.data.image_size,
                            frames_path=cfg.data.frames_path, heldout_every=cfg.data.heldout_every)
    t = time.perf_counter()
    *state, m = step(*state, jnp.asarray(src(0)))
    jax.block_until_ready(m)
    compile_s = time.perf_counter() - t
    t = time.perf_counter()
    for i in range(steps):
        *state, m = step(*state, jnp.asarray(src(i + 1)))
    jax.block_until_ready(m)
    return compile_s, (time.perf_counter() - t) / steps


def train(args):
    from dynin_jax.train.tokenizer import trainer as lfq_trainer

    budget = 60.0 * args.train_minutes
    for downsample in (int(x) for x in args.downsample.split(",")):
        probe = _train_config(args, downsample, 100, 0.0)
        compile_s, step_s = _calibrate_step_time(probe)
        # schedule length from the measured step time so the cosine decay ends with the budget
        total = max(10, int((budget - compile_s - 15.0) / step_s)) if args.train_steps <= 0 else args.train_steps
        cfg = _train_config(args, downsample, total, budget)
        workdir = os.path.join(args.workdir or tempfile.mkdtemp(prefix="tok_bench_"), f"x{downsample}")
        t = time.perf_counter()
        last = lfq_trainer.run(cfg, workdir)
        wall = time.perf_counter() - t
        _emit(bench="lfq_tokenizer_train", downsample=downsample, image_size=args.train_size,
              tokens_per_image=(args.train_size // downsample) ** 2, bits=13, ch=args.ch, batch=args.train_batch,
              dtype=args.dtype, steps=last.get("step"), planned_steps=total, train_wall_s=round(wall, 1),
              calib_step_s=round(step_s, 4), compile_s=round(compile_s, 1),
              images_per_s=round(last.get("images_per_s", 0.0), 1),
              psnr=round(last.get("eval/psnr", float("nan")), 3), ssim=round(last.get("eval/ssim", float("nan")), 4),
              code_usage=round(last.get("eval/usage", float("nan")), 4),
              perplexity=round(last.get("eval/perplexity", float("nan")), 1), heldout=args.heldout,
              source=args.source,
              workdir=workdir)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--part", default="all", choices=("all", "throughput", "train"))
    p.add_argument("--dtype", default="float32", choices=("float32", "bfloat16"))
    p.add_argument("--resolution", type=int, default=64, help="throughput image size (GPU: 256)")
    p.add_argument("--batch", type=int, default=1, help="throughput batch (GPU: 32)")
    p.add_argument("--iters", type=int, default=3)
    p.add_argument("--downsample", default="8", help="comma list of 8,16")
    p.add_argument("--train_size", type=int, default=32, help="training image size (GPU: 128)")
    p.add_argument("--train_batch", type=int, default=16, help="GPU: 64")
    p.add_argument("--train_minutes", type=float, default=1.0, help="wall-clock training budget per tokenizer")
    p.add_argument("--train_steps", type=int, default=0, help="> 0: fixed schedule length instead of calibrating")
    p.add_argument("--ch", type=int, default=32, help="small tokenizer width (GPU: 64)")
    p.add_argument("--num_res_blocks", type=int, default=1, help="GPU: 2")
    p.add_argument("--heldout", type=int, default=256)
    p.add_argument("--source", default="scenes", choices=("scenes", "reach", "frames"),
                   help="training images: generated scenes, reach frames, or simulator renders (--frames_path)")
    p.add_argument("--frames_path", default="", help="--source frames: mjx_libero demo shard dir / .npz")
    p.add_argument("--peak_lr", type=float, default=0.0, help="> 0 overrides configs/tokenizer_mjx.py (1e-3)")
    p.add_argument("--workdir", default="")
    p.add_argument("--cache_dir", default="/tmp/jax_cache_vision_bench",
                   help="persistent compilation cache: the training run reuses the calibration compile")
    args = p.parse_args()
    if args.cache_dir:
        jax.config.update("jax_compilation_cache_dir", args.cache_dir)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    if args.part in ("all", "throughput"):
        throughput(args)
    if args.part in ("all", "train"):
        train(args)


if __name__ == "__main__":
    main()
