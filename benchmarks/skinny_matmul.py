"""A Pallas GEMM for few rows: `x [..., K] @ w [K, N]` with M = prod(x.shape[:-1]) small (a decode step).

At M=35 a decode step's GEMMs are bound by reading `w`. A GEMM library tiles the output in blocks of
~128 columns, so a 4096-wide weight gives ~32 tiles for a GPU's ~132 SMs and most of the card's
bandwidth goes unused. This kernel gives each program a narrow column block (`block_n`, e.g. 32) and,
optionally, a slice of K (`split_k`), so there are enough programs to fill the card; each streams its
[K / split_k, block_n] slab of `w` in `block_k`-row steps against all (padded) rows of `x`.

Lowered through Pallas-Triton on a GPU; elsewhere it runs in Pallas' interpreter (tests, CPU), which
is exact but slow. A probe of `skinny_layers.py --variants pallas_scan`: it did not beat the library GEMMs,
so decoding does not use it (benchmarks/RESULTS.md, decode latency).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl

from dynin_jax.model.cache_attention import Tiling, triton_params, triton_rows


@dataclass(frozen=True)
class SkinnyBlocks(Tiling):
    """Tiling of `skinny_matmul`: output columns per program, K rows per step, K splits, Triton warps/stages.
    `SkinnyBlocks.parse('32x256x1x4x3')`; trailing fields optional."""

    block_n: int = 32
    block_k: int = 256
    split_k: int = 1
    num_warps: int = 4
    num_stages: int = 3


def _kernel(x_ref, w_ref, o_ref, *, block_k: int, steps: int):
    def body(i, acc):
        ks = pl.ds(pl.multiple_of(i * block_k, block_k), block_k)
        return acc + jnp.dot(x_ref[:, ks], w_ref[ks, :], preferred_element_type=jnp.float32)

    acc = jax.lax.fori_loop(0, steps, body, jnp.zeros(o_ref.shape, jnp.float32))
    o_ref[...] = acc.astype(o_ref.dtype)


@functools.partial(jax.jit, static_argnames=("blocks", "interpret"))
def skinny_matmul(x: jax.Array, w: jax.Array, blocks: SkinnyBlocks = SkinnyBlocks(),
                  interpret: bool | None = None) -> jax.Array:
    """x [..., K] @ w [K, N] -> [..., N] in x's dtype (f32 accumulation).

    Needs K % (split_k * block_k) == 0 and N % block_n == 0, block sizes powers of two.
    `interpret=None` interprets everywhere except on a GPU.
    """
    *lead, k = x.shape
    if w.ndim != 2 or w.shape[0] != k:
        raise ValueError(f"skinny_matmul: w must be [K={k}, N], got {tuple(w.shape)}")
    n = w.shape[1]
    b = blocks
    for name, v in (("block_n", b.block_n), ("block_k", b.block_k)):
        if v & (v - 1):
            raise ValueError(f"skinny_matmul: {name}={v} must be a power of two")
    if n % b.block_n or k % (b.split_k * b.block_k):
        raise ValueError(f"skinny_matmul: [K={k}, N={n}] does not tile by block_n={b.block_n}, "
                         f"split_k={b.split_k} x block_k={b.block_k}")
    if interpret is None:
        interpret = jax.default_backend() != "gpu"
    m = 1
    for d in lead:
        m *= d
    mp = triton_rows(m)
    x2 = jnp.pad(x.reshape(m, k), ((0, mp - m), (0, 0))).astype(w.dtype)
    ks = k // b.split_k
    out_dtype = x.dtype if b.split_k == 1 else jnp.float32
    params = None if interpret else triton_params(b.num_warps, b.num_stages)
    extra = {} if params is None else {"compiler_params": params}
    part = pl.pallas_call(
        functools.partial(_kernel, block_k=b.block_k, steps=ks // b.block_k),
        out_shape=jax.ShapeDtypeStruct((b.split_k * mp, n), out_dtype),
        grid=(n // b.block_n, b.split_k),
        in_specs=[pl.BlockSpec((mp, ks), lambda j, s: (0, s)),
                  pl.BlockSpec((ks, b.block_n), lambda j, s: (s, j))],
        out_specs=pl.BlockSpec((mp, b.block_n), lambda j, s: (s, j)),
        interpret=interpret, **extra,
    )(x2, w)
    if b.split_k > 1:
        part = part.reshape(b.split_k, mp, n).sum(0)
    return part[:m].astype(x.dtype).reshape(*lead, n)
