"""How fast do a decode step's weight-bound GEMMs run, and does the weight layout matter? (issue 6)

A cached decode step of the `8b` preset multiplies 35 rows by every layer's weights: 32 layers x
(q, k, v, o: D x D; gate, up: D x F; down: F x D). At M=35 those GEMMs are bound by weight reads, so
the step's floor is the weight bytes over the card's bandwidth. This script times that chain of GEMMs
(no attention, no norms) with the layer weights held four ways, and reports the achieved bandwidth:

- `list`:           one array per layer and matrix (nothing to slice);
- `stacked_static`: [L, ...] stacked arrays indexed with Python ints (unrolled);
- `stacked_scan`:   [L, ...] stacked arrays under `lax.scan` (what training and the decoder use);
- `fused_scan`:     [L, ...] stacked under `lax.scan`, with q/k/v in one [D, 3D] matrix and gate/up in one
  [D, 2F] matrix (fewer, wider GEMMs: at M=35 a D x D GEMM has few output tiles for the card's SMs);
- `pallas_scan`:    `stacked_scan` with every GEMM through `benchmarks/skinny_matmul.py` (narrow column
  blocks, optional split-K), once per tiling in `--pallas-blocks`;
- each also inside a `lax.while_loop` of `--loop-steps` iterations that closes over the weights, as the
  decoder's loop does (`*_in_loop`, time per iteration).

It also counts `copy` instructions in the optimized HLO, since a copy of a weight slice per layer
would triple the bytes moved.

    python benchmarks/skinny_layers.py                       # tiny CPU shapes
    python benchmarks/skinny_layers.py --d 4096 --f 12288 --layers 32 --rows 35   # 8b on a GPU

Prints one JSON line per variant.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import re
import sys

import jax
import jax.numpy as jnp

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from benchmarks.common import median_ms  # noqa: E402
from benchmarks.skinny_matmul import SkinnyBlocks, skinny_matmul  # noqa: E402

MATS = ("q", "k", "v", "o", "gate", "up", "down")


def shapes(d: int, f: int) -> dict[str, tuple[int, int]]:
    return {"q": (d, d), "k": (d, d), "v": (d, d), "o": (d, d), "gate": (d, f), "up": (d, f), "down": (f, d)}


def layer(h, w, mm=jnp.matmul):
    """One block's GEMMs: [B, M, D] -> [B, M, D] (every weight read once); `mm` does each GEMM."""
    a = mm(mm(h, w["q"]) + mm(h, w["k"]) + mm(h, w["v"]), w["o"])
    m = mm(jax.nn.silu(mm(h, w["gate"])) * mm(h, w["up"]), w["down"])
    return h + (a + m) * 0.01


def layer_fused(h, w):
    """`layer` with q/k/v and gate/up fused: the same bytes in 4 GEMMs instead of 7."""
    d, f = w["o"].shape[0], w["down"].shape[0]
    qkv = h @ w["qkv"]
    a = (qkv[..., :d] + qkv[..., d:2 * d] + qkv[..., 2 * d:]) @ w["o"]
    gu = h @ w["gate_up"]
    m = (jax.nn.silu(gu[..., :f]) * gu[..., f:]) @ w["down"]
    return h + (a + m) * 0.01


def fuse(ws):
    """Stacked q/k/v/gate/up -> stacked qkv [L, D, 3D] and gate_up [L, D, 2F] (o, down kept)."""
    return {"qkv": jnp.concatenate([ws["q"], ws["k"], ws["v"]], axis=-1), "o": ws["o"],
            "gate_up": jnp.concatenate([ws["gate"], ws["up"]], axis=-1), "down": ws["down"]}


def chain_fused_scan(ws, h):
    return jax.lax.scan(lambda c, w: (layer_fused(c, w), None), h, ws)[0]


def chain_list(ws, h):
    for w in ws:
        h = layer(h, w)
    return h


def chain_static(ws, h):
    for i in range(next(iter(ws.values())).shape[0]):
        h = layer(h, {k: v[i] for k, v in ws.items()})
    return h


def chain_scan(ws, h):
    return jax.lax.scan(lambda c, w: (layer(c, w), None), h, ws)[0]


def chain_pallas_scan(blocks: SkinnyBlocks, interpret: bool | None = None):
    """`chain_scan` with every GEMM through the few-row Pallas kernel tiled by `blocks`."""
    mm = functools.partial(skinny_matmul, blocks=blocks, interpret=interpret)
    return lambda ws, h: jax.lax.scan(lambda c, w: (layer(c, w, mm), None), h, ws)[0]


def in_loop(chain, steps: int):
    def run(ws, h):
        return jax.lax.fori_loop(0, steps, lambda i, c: chain(ws, c), h)
    return run


def hlo_copies(compiled) -> int:
    """`copy` instructions in a compiled program's optimized HLO."""
    text = compiled.as_text()
    return len(re.findall(r"= [^ ]+ copy\(", text)) + len(re.findall(r"copy-start\(", text))


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--d", type=int, default=64)
    p.add_argument("--f", type=int, default=192)
    p.add_argument("--layers", type=int, default=4)
    p.add_argument("--rows", type=int, default=35)
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--dtype", default="bfloat16")
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--loop-steps", type=int, default=8)
    p.add_argument("--variants", default="list,stacked_static,stacked_scan,fused_scan")
    p.add_argument("--pallas-blocks", default="32x256x1x4x3",
                   help="comma-separated SkinnyBlocks tags for the pallas_scan variant")
    args = p.parse_args(argv)
    dt = jnp.dtype(args.dtype)
    sh = shapes(args.d, args.f)
    wbytes = args.layers * sum(a * b for a, b in sh.values()) * dt.itemsize
    print(json.dumps({"kind": "setup", "backend": jax.default_backend(), "device": jax.devices()[0].device_kind,
                      "d": args.d, "f": args.f, "layers": args.layers, "rows": args.rows, "dtype": args.dtype,
                      "weight_gb": wbytes / 1e9, "jax": jax.__version__}), flush=True)
    key = jax.random.key(0)
    h = jax.random.normal(key, (args.batch, args.rows, args.d), dt)

    def make_stacked():
        ks = jax.random.split(key, len(MATS))
        return {m: (jax.random.normal(k, (args.layers,) + sh[m], dt) * 0.02) for m, k in zip(MATS, ks)}

    runs = []
    for variant in args.variants.split(","):
        if variant == "pallas_scan":
            runs += [(variant, SkinnyBlocks.parse(t)) for t in args.pallas_blocks.split(",")]
        else:
            runs.append((variant, None))
    for variant, blocks in runs:
        stacked = make_stacked()
        if variant == "list":
            ws = [{m: stacked[m][i] + 0 for m in MATS} for i in range(args.layers)]
            jax.block_until_ready(ws)
            del stacked
            chain = chain_list
        elif variant in ("stacked_static", "stacked_scan"):
            ws = stacked
            chain = chain_static if variant == "stacked_static" else chain_scan
        elif variant == "fused_scan":
            ws = jax.block_until_ready(fuse(stacked))
            del stacked
            chain = chain_fused_scan
        elif variant == "pallas_scan":
            ws = stacked
            chain = chain_pallas_scan(blocks)
        else:
            raise SystemExit(f"unknown variant {variant!r} (list, stacked_static, stacked_scan, fused_scan, "
                             "pallas_scan)")
        for name, fn, per in ((variant, chain, 1),
                              (variant + "_in_loop", in_loop(chain, args.loop_steps), args.loop_steps)):
            try:
                compiled = jax.jit(fn).lower(ws, h).compile()
            except Exception as e:  # a tiling Triton cannot compile: say so, go on with the next
                print(json.dumps({"kind": "gemm_chain", "variant": name, "blocks": blocks and blocks.tag(),
                                  "error": f"{type(e).__name__}: {str(e)[:300]}"}), flush=True)
                continue
            ms = median_ms(compiled, (ws, h), args.repeats) / per
            print(json.dumps({"kind": "gemm_chain", "variant": name, "blocks": blocks and blocks.tag(),
                              "ms_per_step": ms,
                              "achieved_gbs": wbytes / (ms / 1e3) / 1e9, "hlo_copies": hlo_copies(compiled)}),
                  flush=True)
        del ws


if __name__ == "__main__":
    main()
