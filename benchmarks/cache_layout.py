"""Does the K/V cache layout change the XLA softmax path of a cached step? (issue 6)

A cached decoding step attends T queries to C cached keys per layer. XLA's GEMMs for it batch over
(B, N): with the cache stored [B, C, N, H] (positions before heads, the KVCache layout again since the
thirteenth session, for the prefill and the Pallas kernel) XLA first transposes the cached keys and
values to [B, N, ...], 2 x C x N x H values per layer and step; stored [B, N, C, H] (the ninth to twelfth
sessions' layout) the GEMMs read it as it is. This times one layer's XLA cached attention both ways at
the `8b` decode shapes and counts transposes/copies of cache-sized arrays in the optimized HLO.

    python benchmarks/cache_layout.py                  # 8b shapes: T=35, C=2048, N=32, H=128
    python benchmarks/cache_layout.py --dtype bfloat16  # on a GPU

Prints one JSON line per layout.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from benchmarks.common import median_ms  # noqa: E402
from dynin_jax.model.attention import attention_with_context  # noqa: E402


def positions_first(q, k, v, k_ctx_bcnh, v_ctx_bcnh):
    """The KVCache layout [B, C, N, H] through the model's own `attention_with_context`."""
    return attention_with_context(q, k, v, None, k_ctx_bcnh, v_ctx_bcnh, None, "xla")


def heads_first(q, k, v, k_ctx_bnch, v_ctx_bnch):
    """The ninth to twelfth sessions' layout [B, N, C, H]: the same two-part softmax, its GEMMs batched
    over (B, N) reading the cache as stored."""
    scale = 1.0 / float(np.sqrt(q.shape[-1]))
    la = jnp.einsum("btnh,bnsh->bnts", q, k_ctx_bnch, preferred_element_type=jnp.float32) * scale
    lb = jnp.einsum("btnh,bsnh->bnts", q, k, preferred_element_type=jnp.float32) * scale
    m = jnp.maximum(la.max(-1, keepdims=True), lb.max(-1, keepdims=True))
    pa, pb = jnp.exp(la - m), jnp.exp(lb - m)
    den = pa.sum(-1, keepdims=True) + pb.sum(-1, keepdims=True)
    dt = q.dtype
    out = (jnp.einsum("bnts,bnsh->btnh", (pa / den).astype(dt), v_ctx_bnch, preferred_element_type=jnp.float32)
           + jnp.einsum("bnts,bsnh->btnh", (pb / den).astype(dt), v, preferred_element_type=jnp.float32))
    return out.astype(dt)


def cache_transposes(compiled, cache_size: int) -> int:
    """transpose / copy instructions in the optimized HLO whose result is as large as one cached K or V."""
    n = 0
    for line in compiled.as_text().splitlines():
        m = re.search(r"= \w+\[([\d,]+)\]\S* (transpose|copy)\(", line)
        if m and int(np.prod([int(d) for d in m.group(1).split(",")])) == cache_size:
            n += 1
    return n


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--queries", type=int, default=35)
    p.add_argument("--context", type=int, default=2048)
    p.add_argument("--heads", type=int, default=32)
    p.add_argument("--head-dim", type=int, default=128)
    p.add_argument("--dtype", default="float32")
    p.add_argument("--repeats", type=int, default=20)
    args = p.parse_args(argv)
    b, t, c, n, h = args.batch, args.queries, args.context, args.heads, args.head_dim
    dt = jnp.dtype(args.dtype)
    rng = np.random.default_rng(0)
    q, k, v = (jnp.asarray(rng.normal(size=(b, t, n, h)), dt) for _ in range(3))
    kc, vc = (jnp.asarray(rng.normal(size=(b, c, n, h)), dt) for _ in range(2))
    runs = {"positions_first [B,C,N,H]": (positions_first, (q, k, v, kc, vc)),
            "heads_first [B,N,C,H]": (heads_first, (q, k, v, kc.swapaxes(1, 2), vc.swapaxes(1, 2)))}
    outs = {}
    print(json.dumps({"kind": "setup", "backend": jax.default_backend(), "device": jax.devices()[0].device_kind,
                      "batch": b, "queries": t, "context": c, "heads": n, "head_dim": h, "dtype": args.dtype,
                      "cache_mb_per_layer": 2 * b * c * n * h * dt.itemsize / 1e6}), flush=True)
    for name, (fn, a) in runs.items():
        compiled = jax.jit(fn).lower(*a).compile()
        outs[name] = np.asarray(jax.block_until_ready(compiled(*a)), np.float32)
        print(json.dumps({"kind": "cache_layout", "layout": name, "ms": median_ms(compiled, a, args.repeats),
                          "cache_transposes": cache_transposes(compiled, b * c * n * h)}), flush=True)
    a, b_ = outs.values()
    err = float(np.max(np.abs(a - b_)))
    print(json.dumps({"kind": "agreement", "max_abs_diff": err}), flush=True)


if __name__ == "__main__":
    main()
