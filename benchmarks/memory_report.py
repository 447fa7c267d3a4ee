"""Peak memory per device of the compiled train step for a preset on N (fake) devices.

  python benchmarks/memory_report.py --preset 8b --devices 8 32 --seq 2048 --batch-per-device 1

Each device count runs in a subprocess with `--xla_force_host_platform_device_count=N` (CPU), so
nothing is allocated: params, optimizer state and the gradient accumulator are abstract
(`jax.eval_shape` + shardings), and the grad and apply programs are lowered and compiled only.
Peak per device = persistent state (params + Adam moments + grad accumulator, per-device shards)
+ the larger of the two programs' temporaries (XLA buffer assignment on the CPU backend; the GPU's
differs in detail, notably cuDNN attention needs less scratch than the XLA attention compiled here).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")


def child(args):
    sys.path.insert(0, ROOT)
    import jax
    import numpy as np

    from benchmarks.common import layout_for_seq, random_batch
    from dynin_jax import model as model_lib
    from dynin_jax.model.partitioning import activation_sharding
    from dynin_jax.objectives import Objective, make_layouts
    from dynin_jax.tokens import TokenSpace
    from dynin_jax.train import sharding as sh
    from dynin_jax.train.config import MeshSection, OptimSection
    from dynin_jax.train.optimizer import learning_rate_schedule, make_optimizer
    from dynin_jax.train.step import LossSettings, make_apply_fn, make_grad_fn

    n = jax.device_count()
    space = TokenSpace.dynin_omni()
    mcfg = model_lib.ModelConfig.preset(args.preset, space.total, dtype="bfloat16", attention_impl="xla",
                                        remat_policy=args.remat, scan_layers=True)
    mesh = sh.make_mesh(MeshSection(data=1, fsdp=-1, tensor=args.tensor))
    graphdef, abstract = model_lib.abstract_params(mcfg)
    p_shard = sh.param_shardings(mesh, abstract, model_lib.param_logical_axes(abstract))
    optim = OptimSection()
    tx = make_optimizer(optim)
    abs_opt = jax.eval_shape(tx.init, abstract)
    o_shard = sh.opt_state_shardings(tx, abs_opt, p_shard, mesh)
    with_s = lambda t, s: jax.tree.map(lambda x, y: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=y), t, s)  # noqa: E731
    a_params, a_opt = with_s(abstract, p_shard), with_s(abs_opt, o_shard)

    def per_device_bytes(tree):
        total = 0
        for x in jax.tree.leaves(tree):
            shard = x.sharding.shard_shape(x.shape)
            total += int(np.prod(shard)) * x.dtype.itemsize
        return total

    state_bytes = per_device_bytes(a_params) * 2 + per_device_bytes(a_opt)  # params + gradient sum (donated to the grad fn) + Adam
    layouts = make_layouts(layout_for_seq(args.seq))
    settings = LossSettings(256, 0.2, 1e-3)
    batch_size = args.batch_per_device * mesh.shape["data"] * mesh.shape["fsdp"]
    rows = []
    for obj in (Objective.PO, Objective.WM):
        batch = random_batch(obj, layouts, layout_for_seq(args.seq), space, 256, 1)
        bs = sh.batch_sharding(mesh)
        a_batch = {k: jax.ShapeDtypeStruct((batch_size,) + v.shape[1:], v.dtype, sharding=bs) for k, v in batch.items()}
        fn = make_grad_fn(graphdef, layouts[obj], space, settings, mesh, sh.ACTIVATION_RULES, p_shard)
        lower_target = getattr(fn, "jitted", fn)
        with activation_sharding(mesh, sh.ACTIVATION_RULES):
            comp = lower_target.lower(a_params, a_params, a_batch, jax.random.key(0), np.int32(0), np.int32(0),
                                      np.float32(1)).compile()
        m = comp.memory_analysis()
        rows.append((obj.value, m.temp_size_in_bytes, m.argument_size_in_bytes, m.output_size_in_bytes))
    apply_fn = make_apply_fn(tx, learning_rate_schedule(optim))
    comp = apply_fn.lower(a_params, a_opt, a_params, np.int32(0)).compile()
    ma = comp.memory_analysis()
    temp = max([r[1] for r in rows] + [ma.temp_size_in_bytes])
    peak = state_bytes + temp
    print(json.dumps({"bench": "memory_report", "preset": args.preset, "devices": n, "mesh": dict(mesh.shape),
                      "seq": args.seq, "batch_per_device": args.batch_per_device, "remat": args.remat,
                      "params": model_lib.count_params(abstract),
                      "state_gib_per_device": state_bytes / 2**30,
                      "grad_temp_gib": {r[0]: r[1] / 2**30 for r in rows},
                      "apply_temp_gib": ma.temp_size_in_bytes / 2**30,
                      "peak_gib_per_device": peak / 2**30, "fits_80gb": peak < 80e9}), flush=True)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--preset", default="8b")
    p.add_argument("--devices", type=int, nargs="+", default=[8, 32])
    p.add_argument("--seq", type=int, default=2048)
    p.add_argument("--batch-per-device", type=int, default=1)
    p.add_argument("--remat", default="full")
    p.add_argument("--tensor", type=int, default=1)
    p.add_argument("--child", action="store_true")
    args = p.parse_args()
    if args.child:
        return child(args)
    for n in args.devices:
        env = dict(os.environ, JAX_PLATFORMS="cpu",
                   XLA_FLAGS=f"--xla_force_host_platform_device_count={n}")
        cmd = [sys.executable, __file__, "--child", "--preset", args.preset, "--seq", str(args.seq),
               "--batch-per-device", str(args.batch_per_device), "--remat", args.remat, "--tensor", str(args.tensor)]
        subprocess.run(cmd, env=env, check=True)


if __name__ == "__main__":
    main()
