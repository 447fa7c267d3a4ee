"""Training throughput and MFU of the real train step (grad of `request_loss` + AdamW apply).

  python benchmarks/train_mfu.py --preset 1b --seq 2048 --batch 8            # one GPU, bf16, cuDNN
  python benchmarks/train_mfu.py --preset tiny --seq 256 --batch 2 --dtype float32 --attention xla   # CPU smoke

Prints one JSON line per objective layout and one for the mixed schedule (PO:WM:TU:GP 0.65:0.20:0.05:0.10,
4 requests per micro-step, apply included). MFU = model FLOPs (3 x forward, full bidirectional
attention, head on the target span; remat recomputation not counted) / step time / peak.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from dynin_jax.train.launch import set_gpu_xla_flags  # noqa: E402

set_gpu_xla_flags()

import jax  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks.common import emit, forward_flops, layout_for_seq, random_batch  # noqa: E402
from benchmarks.profile_summary import summarize, trace_calls  # noqa: E402
from dynin_jax import model as model_lib  # noqa: E402
from dynin_jax.objectives import Objective, ObjectiveSchedule, make_layouts, target_vocab_range  # noqa: E402
from dynin_jax.tokens import TokenSpace  # noqa: E402
from dynin_jax.train.config import OptimSection  # noqa: E402
from dynin_jax.train.optimizer import learning_rate_schedule, make_optimizer  # noqa: E402
from dynin_jax.train.step import (LossSettings, make_apply_fn, make_grad_fn, without_full_attn_mask,  # noqa: E402
                                  zero_grads)


def timed(fn, iters: int) -> list[float]:
    out = []
    for _ in range(iters):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        out.append(time.perf_counter() - t0)
    return out


def peak_gib(dev) -> float | None:
    """The device's peak bytes in use so far in this process (GiB); None where the backend keeps no stats."""
    stats = dev.memory_stats() or {}
    return round(stats["peak_bytes_in_use"] / 2**30, 2) if "peak_bytes_in_use" in stats else None


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--preset", default="tiny")
    p.add_argument("--seq", type=int, default=256)
    p.add_argument("--batch", type=int, default=2)
    p.add_argument("--dtype", default="bfloat16")
    p.add_argument("--attention", default="cudnn" if jax.default_backend() == "gpu" else "xla")
    p.add_argument("--remat", default="minimal_with_attention")
    p.add_argument("--layers", default="scan", choices=["scan", "unrolled"],
                   help="scan over the stacked layer weights (default) or a Python loop over them (static "
                        "slices: no per-layer dynamic weight slices for the GEMM fusions to copy)")
    p.add_argument("--iters", type=int, default=5)
    p.add_argument("--peak-tflops", type=float, default=989.0, help="dense bf16 peak per device")
    p.add_argument("--objectives", default="po,wm,gp,tu,mixed")
    p.add_argument("--space", default=None, help="token space (default: dynin_omni, tiny for the tiny preset)")
    p.add_argument("--profile", default=None, metavar="DIR",
                   help="also trace 2 steps of each objective into DIR/<objective> and print a kernel-time summary")
    args = p.parse_args()

    space = TokenSpace.by_name(args.space or ("tiny" if args.preset == "tiny" else "dynin_omni"))
    num_bins = min(256, space.action_size)
    mcfg = model_lib.ModelConfig.preset(args.preset, space.total, dtype=args.dtype, attention_impl=args.attention,
                                        remat_policy=args.remat, scan_layers=args.layers == "scan", max_seq_len=max(4096, args.seq))
    lcfg = layout_for_seq(args.seq)
    layouts = make_layouts(lcfg)
    settings = LossSettings(num_bins, 0.2, 1e-3)
    tx = make_optimizer(OptimSection(peak_lr=1e-5, warmup_steps=10, total_steps=1000))
    graphdef, params = model_lib.init(mcfg, jax.random.key(0))
    opt_state = jax.jit(tx.init)(params)
    apply_fn = make_apply_fn(tx, learning_rate_schedule(OptimSection(peak_lr=1e-5, warmup_steps=10, total_steps=1000)))
    n_params = model_lib.count_params(params)
    dev = jax.devices()[0]
    common = dict(device=dev.device_kind, backend=jax.default_backend(), jax=jax.__version__, preset=args.preset,
                  params=n_params, batch=args.batch, dtype=args.dtype, attention=args.attention, remat=args.remat,
                  layers=args.layers)
    key = jax.random.key(1)
    grad_fns, batches, flops = {}, {}, {}
    for obj in Objective:
        layout = layouts[obj]
        vs, ve = target_vocab_range(layout, space, num_bins)
        grad_fns[obj] = make_grad_fn(graphdef, layout, space, settings)
        host = random_batch(obj, layouts, lcfg, space, num_bins, args.batch, seed=int(obj == Objective.WM))
        batches[obj] = jax.device_put(without_full_attn_mask(host))  # as the train loop feeds it
        flops[obj] = 3 * args.batch * forward_flops(mcfg, layout.length, layout.target.length, ve - vs)

    wanted = args.objectives.split(",")
    w = np.float32(1.0)
    zeros = zero_grads()
    acc = [zeros(params)]  # the donated gradient sum, fed back call after call

    def grad_call(obj, n=0, r=0, weight=w):
        acc[0], metrics = grad_fns[obj](params, acc[0], batches[obj], key, np.int32(n), np.int32(r), weight)
        return acc[0], metrics
    for obj in Objective:
        if obj.value not in wanted:
            continue
        t0 = time.perf_counter()
        jax.block_until_ready(grad_call(obj))
        compile_s = time.perf_counter() - t0
        times = timed(lambda: grad_call(obj), args.iters)
        t = statistics.median(times)
        L = layouts[obj].length
        emit({**common, "bench": "train_grad", "objective": obj.value, "seq": L, "step_ms": 1e3 * t,
              "tokens_per_s": args.batch * L / t, "tflops_per_device": flops[obj] / t / 1e12,
              "mfu": flops[obj] / t / (args.peak_tflops * 1e12),
              "compile_s": compile_s, "peak_gib": peak_gib(dev), "times_ms": [round(1e3 * x, 2) for x in times]})
        if args.profile:
            try:
                path = trace_calls(lambda: grad_call(obj),
                                   os.path.join(args.profile, obj.value), calls=2)
                emit({**common, "bench": "profile", "objective": obj.value, **summarize(path, calls=2)})
            except Exception as e:  # a profiler that cannot trace here must not cost the timings
                emit({**common, "bench": "profile_error", "objective": obj.value,
                      "error": f"{type(e).__name__}: {e}"[:500]})

    if "mixed" in wanted:
        sched = ObjectiveSchedule({"po": 0.65, "wm": 0.20, "tu": 0.05, "gp": 0.10}, 4)

        def update(params, opt_state, n):
            grads = zeros(params)
            for r, obj in enumerate(sched.at(n)):
                grads, _ = grad_fns[obj](params, grads, batches[obj], key, np.int32(n), np.int32(r),
                                         np.float32(0.25))
            return apply_fn(params, opt_state, grads, np.int32(n))

        # compile every objective the schedule will use (not only update 0's) outside the timing
        for obj in sorted(set(sched.period), key=lambda o: o.value):
            jax.block_until_ready(grad_call(obj))
        acc.clear()  # the sums of the per-objective timings are no longer needed
        params, opt_state, _ = update(params, opt_state, 0)  # warm-up (apply compile)
        total_t, total_tok, total_flops = 0.0, 0, 0.0
        period = len(sched.period) // 4  # updates per schedule period
        times = []
        for n in range(1, 1 + max(args.iters, period)):
            t0 = time.perf_counter()
            params, opt_state, m = update(params, opt_state, n)
            jax.block_until_ready(m)
            dt = time.perf_counter() - t0
            times.append(dt)
            total_t += dt
            total_tok += sum(args.batch * layouts[o].length for o in sched.at(n))
            total_flops += sum(flops[o] for o in sched.at(n))
        # what of an update is not gradient work: the apply alone and the zeroing of the sum alone
        grads, state = zeros(params), [params, opt_state]

        def apply_once():  # params and optimizer state are donated: feed each call's outputs to the next
            state[0], state[1], m = apply_fn(state[0], state[1], grads, np.int32(1))
            return m
        apply_ms = timed(apply_once, 3)
        zero_ms = timed(lambda: zeros(state[0]), 3)
        emit({**common, "bench": "train_update_mixed", "requests_per_update": 4, "updates": len(times),
              "apply_ms": 1e3 * statistics.median(apply_ms), "zero_grads_ms": 1e3 * statistics.median(zero_ms),
              "update_ms": 1e3 * total_t / len(times), "tokens_per_s": total_tok / total_t,
              "tflops_per_device": total_flops / total_t / 1e12,
              "mfu": total_flops / total_t / (args.peak_tflops * 1e12), "peak_gib": peak_gib(dev),
              "times_ms": [round(1e3 * x, 2) for x in times]})


if __name__ == "__main__":
    main()
