"""Bidirectional attention kernels at a training shape: forward and forward+backward time, and agreement.

  python benchmarks/attention_kernels.py                       # 1b training shape on a GPU (B 16, T 2048, 16 x 128)
  python benchmarks/attention_kernels.py --impls xla,xla_masked --batch 1 --seq 128 --heads 2   # CPU smoke

Implementations (what the model's `dot_product_attention` runs, plus one outside kernel):
  cudnn_lengths   cuDNN with every row's length passed as key lengths (the PADDING mask; what a batch with
                  `attn_mask` gets; before 7f260ae query lengths were passed as well)
  cudnn_unmasked  cuDNN with no mask (what `attn_mask=None` gets)
  xla, xla_masked XLA without / with an all-True mask
  mgpu            Pallas Mosaic-GPU flash attention (Hopper; no mask support), block sizes from --mgpu-blocks
One JSON line per implementation: fwd_ms, fwd_bwd_ms, TFLOP/s (backward counted as 2.5 forwards) and the largest
difference of out/dq/dk/dv from the first implementation listed, relative to its largest magnitude.
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks.common import emit, median_ms  # noqa: E402
from dynin_jax.model.attention import dot_product_attention  # noqa: E402


def make_impl(name: str, batch: int, seq: int, mgpu_blocks: tuple[int, int, int]):
    """name -> f(q, k, v) [B, T, N, H] -> [B, T, N, H]."""
    full = jnp.ones((batch, seq), bool)
    if name == "cudnn_lengths":
        return lambda q, k, v: dot_product_attention(q, k, v, full, "cudnn")
    if name == "cudnn_unmasked":
        return lambda q, k, v: dot_product_attention(q, k, v, None, "cudnn")
    if name == "xla":
        return lambda q, k, v: dot_product_attention(q, k, v, None, "xla")
    if name == "xla_masked":
        return lambda q, k, v: dot_product_attention(q, k, v, full, "xla")
    if name == "mgpu":
        from jax.experimental.pallas.ops.gpu import attention_mgpu as am
        bq, bkv, wgs = mgpu_blocks
        cfg = am.TuningConfig(block_q=bq, block_kv=bkv, max_concurrent_steps=2, compute_wgs_bwd=wgs,
                              block_q_dkv=64, block_kv_dkv=128 if wgs == 1 else 64,
                              block_q_dq=128 if wgs == 1 else 64, block_kv_dq=64)
        # the kernel applies no softmax scale; a model would fold 1/sqrt(H) into RoPE's output
        return lambda q, k, v: am.attention(q * jnp.asarray(q.shape[-1] ** -0.5, q.dtype), k, v, config=cfg)
    raise ValueError(f"unknown implementation {name!r}; expected cudnn_lengths, cudnn_unmasked, xla, "
                     "xla_masked or mgpu")


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--impls", default="cudnn_lengths,cudnn_unmasked,mgpu")
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--seq", type=int, default=2048)
    p.add_argument("--heads", type=int, default=16)
    p.add_argument("--head-dim", type=int, default=128)
    p.add_argument("--dtype", default="bfloat16")
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--mgpu-blocks", default="128,128,1", help="block_q,block_kv,compute_wgs_bwd")
    args = p.parse_args(argv)
    b, t, n, h = args.batch, args.seq, args.heads, args.head_dim
    blocks = tuple(int(x) for x in args.mgpu_blocks.split(","))
    if len(blocks) != 3:
        raise ValueError(f"--mgpu-blocks={args.mgpu_blocks!r}: expected block_q,block_kv,compute_wgs_bwd")
    rng = np.random.default_rng(0)
    q, k, v, g = (jnp.asarray(rng.normal(size=(b, t, n, h)), args.dtype) for _ in range(4))
    flops_fwd = 4 * b * t * t * n * h
    common = dict(bench="attention_kernels", device=jax.devices()[0].device_kind, jax=jax.__version__, batch=b,
                  seq=t, heads=n, head_dim=h, dtype=args.dtype)
    ref = None
    for name in args.impls.split(","):
        try:
            f = make_impl(name, b, t, blocks)
            fwd = jax.jit(f)
            bwd = jax.jit(jax.grad(lambda q, k, v, f=f: jnp.sum(f(q, k, v).astype(jnp.float32) * g.astype(jnp.float32)),
                                   argnums=(0, 1, 2)))
            out = [np.asarray(fwd(q, k, v), np.float32)] + [np.asarray(x, np.float32) for x in bwd(q, k, v)]
            if ref is None:
                ref = out
            diff = {nm: float(np.abs(a - r).max() / max(float(np.abs(r).max()), 1e-30))
                    for nm, a, r in zip(("out", "dq", "dk", "dv"), out, ref)}
            tf, tb = median_ms(fwd, (q, k, v), args.repeats), median_ms(bwd, (q, k, v), args.repeats)
            emit({**common, "impl": name, "fwd_ms": tf, "fwd_bwd_ms": tb, "fwd_tflops": flops_fwd / tf / 1e9,
                  "fwd_bwd_tflops": 3.5 * flops_fwd / tb / 1e9, "rel_diff_vs_first": diff})
        except Exception as e:  # one kernel that cannot run here must not cost the others' numbers
            emit({**common, "impl": name, "error": f"{type(e).__name__}: {e}"[:500]})


if __name__ == "__main__":
    main()
