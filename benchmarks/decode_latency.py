r"""Action-decoding latency (paper §5.7, Tables throughput / dinfer_control_tradeoff) and cache fidelity.

Latency protocol: batch 1, a Policy query with ~`--context` visible tokens (current image, instruction,
goal image) and a 35-token chunk; random weights. For each schedule (base = 1 token per step, BL7,
BL35 with tau 0.9) with and without context reuse it times the jitted decode program (median / p90
over `--repeats` calls, each ending in block_until_ready). Random weights give near-uniform
confidences, so threshold schedules realize ~35 evaluations; the script therefore also times the
same program with k tokens per step (1, 2, 5 and 35 evaluations), fits latency = prefill + (E - 1)
x step, and reports the latency at the paper's evaluation counts (35, 5.14, 1.73 or `--evals`).
The floor is prefill FLOPs / matmul rate + (E - 1) x per-step weight bytes / bandwidth, with the
rates measured here (bf16 matmul, streaming multiply) unless passed as flags.

  python benchmarks/decode_latency.py                                   # tiny preset on CPU
  python benchmarks/decode_latency.py --preset 8b --dtype bfloat16 --context 2048 --num-bins 256 \
      --repeats 10 --compile-cache .cache/jax_bench         # one H100 (sections: --sections decode|fixed)
  python benchmarks/decode_latency.py --agreement runs/tiny/checkpoints # cache vs no-cache fidelity

Every line of output is one JSON object.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import sys
import time
import types

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from benchmarks.profile_summary import summarize, trace_calls  # noqa: E402
from dynin_jax import model as model_lib  # noqa: E402
from dynin_jax.data.samples import ExampleSampler, tokenize_episode  # noqa: E402
from dynin_jax.data.synthetic import generate_dataset  # noqa: E402
from dynin_jax.inference import (DecodeSettings, SpanSchedule, build_query, fused_decode_params,  # noqa: E402
                                 make_decoder, model_backbone, single_layout)
from dynin_jax.inference.backbone import cached_step_attention, check_context_attention  # noqa: E402
from dynin_jax.inference.fidelity import action_fidelity  # noqa: E402
from dynin_jax.inference.layouts import DecodeLayout, instruction_span  # noqa: E402
from dynin_jax.inference.policy import Policy  # noqa: E402
from dynin_jax.objectives import LayoutConfig, make_layout as spec_layout, serialize  # noqa: E402
from dynin_jax.tokens import Modality, TokenSpace  # noqa: E402

PAPER_MS = {"base": 3795.7, "bl7": 383.6, "bl35": 130.2}   # B200, paper Table dinfer_control_tradeoff
PAPER_EVALS = {"base": 35.0, "bl7": 5.14, "bl35": 1.73}


def emit(**kw):
    print(json.dumps(kw, sort_keys=False), flush=True)


def timed(fn, repeats: int) -> dict:
    """Compile + warm up once, then `repeats` timed calls -> median / p90 ms and the last result."""
    out = jax.block_until_ready(fn())
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn())
        times.append((time.perf_counter() - t0) * 1e3)
    return {"median_ms": float(np.median(times)), "p90_ms": float(np.percentile(times, 90)),
            "min_ms": float(np.min(times)), "out": out}


def digest(x) -> str:
    """Short SHA-1 of an array's bytes: equal decoded tokens across runs (e.g. XLA flag sets) at a glance."""
    return hashlib.sha1(np.ascontiguousarray(np.asarray(x)).tobytes()).hexdigest()[:12]


def profile(args, label: str, fn, **extra) -> None:
    """With --profile: trace 2 calls of `fn` and emit where the device time went."""
    if args.profile:
        try:
            path = trace_calls(fn, os.path.join(args.profile, label), calls=2)
            emit(kind="profile", label=label, **extra, **summarize(path, calls=2))
        except Exception as e:  # a profiler that cannot trace here must not cost the timings
            emit(kind="profile_error", label=label, error=f"{type(e).__name__}: {e}"[:500])


# ---- rates -----------------------------------------------------------------------------------------
def measure_matmul_tflops(dtype, n: int, repeats: int) -> float:
    a = jax.random.normal(jax.random.key(0), (n, n), dtype)
    f = jax.jit(lambda x: x @ x)
    t = timed(lambda: f(a), repeats)["median_ms"]
    return 2 * n ** 3 / (t / 1e3) / 1e12


def measure_bandwidth_gbs(mib: int, repeats: int) -> float:
    x = jnp.ones((mib * 2 ** 20 // 4,), jnp.float32)
    f = jax.jit(lambda v: v * 1.0001)
    t = timed(lambda: f(x), repeats)["median_ms"]
    return 2 * x.nbytes / (t / 1e3) / 1e9   # read + write


# ---- model and query -------------------------------------------------------------------------------
def make_layout(context: int, action_len: int) -> LayoutConfig:
    """PO with a goal image: visible context = 2 images + instruction + 7 delimiters = `context`."""
    image = (context - 7 - 64) // 2
    instruction = context - 7 - 2 * image
    return LayoutConfig(image_tokens=image, instruction_len=instruction, action_len=action_len, po_goal=True)


def floor_terms(cfg: model_lib.ModelConfig, seq_len: int, num_bins: int) -> tuple[float, float]:
    """(prefill FLOPs, per-step weight bytes) of one query."""
    p = cfg.num_params(include_embeddings=False)
    attn = 4 * cfg.n_layers * seq_len * seq_len * cfg.qkv_width
    flops = 2 * p * seq_len + attn + 2 * cfg.d_model * num_bins * 35
    weight_bytes = (p + cfg.d_model * num_bins) * jnp.dtype(cfg.weight_dtype).itemsize
    return float(flops), float(weight_bytes)


def latency_run(args) -> None:
    space = TokenSpace.dynin_omni() if args.preset in ("1b", "8b") else TokenSpace.tiny()
    impl = args.attention or ("cudnn" if jax.default_backend() == "gpu" and args.dtype != "float32" else "xla")
    cfg = model_lib.ModelConfig.preset(args.preset, space.total, dtype=args.dtype, param_dtype=args.dtype,
                                       attention_impl=impl, max_seq_len=max(4096, args.context + 64))
    lc = make_layout(args.context, args.chunk)
    layout = single_layout("po", lc, po_goal=True)
    emit(kind="setup", backend=jax.default_backend(), device=str(jax.devices()[0].device_kind),
         preset=args.preset, dtype=args.dtype, attention=impl, scan_layers=cfg.scan_layers,
         xla_flags=os.environ.get("XLA_FLAGS", ""),
         context_attention=args.context_attention,
         context_attention_resolved=cached_step_attention(args.context_attention, cfg.head_dim),
         seq_len=layout.length, context=layout.length - args.chunk, chunk=args.chunk, batch=args.batch,
         params=cfg.num_params(), jax=jax.__version__)

    t0 = time.perf_counter()
    params = jax.jit(model_lib.init_params, static_argnums=0)(cfg, jax.random.key(0))
    graphdef, _ = model_lib.abstract_params(cfg)
    jax.block_until_ready(params)
    emit(kind="init", seconds=time.perf_counter() - t0)

    rng = np.random.default_rng(0)
    vis = space.range(Modality.VISION)
    parts = {"image": rng.integers(*vis, (args.batch, lc.image_tokens)),
             "goal_image": rng.integers(*vis, (args.batch, lc.image_tokens)),
             "instruction": instruction_span([list(range(65, 85))] * args.batch, lc.instruction_len, space)}
    tokens = jnp.asarray(build_query(layout, parts, space, args.batch))
    # what Policy decodes with: q/k/v and gate/up fused, one copy of the layer weights on the device
    backbone = model_backbone(graphdef, context_attention_impl=args.context_attention, fused_projections=True)
    params = jax.block_until_ready(jax.jit(fused_decode_params)(params))
    key = jax.random.key(0)
    caches = {"both": ("none", "prefix"), "none": ("none",), "prefix": ("prefix",)}[args.cache]

    programs = {}

    def program(action: SpanSchedule, cache: str):
        if (action, cache) not in programs:  # one compile per distinct program (8b compiles are slow)
            programs[action, cache] = make_decoder(backbone, layout, space, DecodeSettings(action=action, cache=cache),
                                                   num_bins=args.num_bins)
        dec = programs[action, cache]
        return lambda: dec(params, tokens, key)

    presets = {"base": SpanSchedule("base", tokens_per_step=1), "bl1": SpanSchedule("threshold", tau=args.tau, block_len=1),
               "bl7": SpanSchedule("threshold", tau=args.tau, block_len=7),
               "bl35": SpanSchedule("threshold", tau=args.tau, block_len=35)}
    sections = set(args.sections.split(","))
    for name in args.schedules.split(",") if "decode" in sections else ():
        for cache in caches:
            fn = program(presets[name], cache)
            t = timed(fn, args.repeats)
            profile(args, f"{name}_{cache}", fn)
            evals = float(np.mean(np.asarray(t["out"].evals)))
            emit(kind="decode", schedule=name, cache=cache, evals_per_chunk=evals, query_ms=t["median_ms"],
                 p90_ms=t["p90_ms"], effective_tps=args.chunk / (t["median_ms"] / 1e3),
                 tpf=args.chunk / evals, ms_per_action=t["median_ms"] / (args.chunk // 7),
                 paper_b200_ms=PAPER_MS.get(name))

    # fixed evaluation counts: base with k tokens per step -> E = ceil(35 / k) evaluations
    flops, wbytes = floor_terms(cfg, layout.length, args.num_bins)
    mm = args.matmul_tflops or measure_matmul_tflops(cfg.compute_dtype, args.matmul_n, args.repeats)
    bw = args.bandwidth_gbs or measure_bandwidth_gbs(args.bandwidth_mib, args.repeats)
    emit(kind="rates", matmul_tflops=mm, bandwidth_gbs=bw, measured_matmul=args.matmul_tflops is None,
         measured_bandwidth=args.bandwidth_gbs is None, prefill_tflop=flops / 1e12, step_weight_gb=wbytes / 1e9)
    paper_evals = [float(x) for x in args.evals.split(",")]
    if "fixed" not in sections:
        return
    for cache in caches:
        pts = []
        ks = (args.chunk, math.ceil(args.chunk / 2), 7, 1) if args.fixed_k is None else \
            tuple(int(x) for x in args.fixed_k.split(","))
        if len(set(ks)) < 2:
            raise SystemExit(f"--fixed-k {args.fixed_k!r}: the fit needs at least two distinct values")
        for k in ks:
            fn = program(SpanSchedule("base", tokens_per_step=k), cache)
            t = timed(fn, args.repeats)
            e = float(np.asarray(t["out"].evals)[0])
            profile(args, f"fixed_{cache}_e{int(e)}", fn, evals=e)
            pts.append((e, t["median_ms"]))
            emit(kind="fixed_evals", cache=cache, tokens_per_step=k, evals=e, query_ms=t["median_ms"],
                 p90_ms=t["p90_ms"], tokens_sha1=digest(t["out"].tokens))
        e, ms = np.asarray(pts).T
        step_ms, prefill_ms = np.polyfit(e - 1, ms, 1)
        emit(kind="fit", cache=cache, prefill_ms=float(prefill_ms), step_ms=float(step_ms))
        for ev in paper_evals:
            q = prefill_ms + (ev - 1) * step_ms
            floor = flops / (mm * 1e12) * 1e3 + (ev - 1) * wbytes / (bw * 1e9) * 1e3
            emit(kind="at_evals", cache=cache, evals=ev, query_ms=float(q), effective_tps=args.chunk / (q / 1e3),
                 floor_ms=floor, ratio_to_floor=float(q / floor))


# ---- cache fidelity on a trained checkpoint --------------------------------------------------------
def heldout_po(policy, n: int, seed: int):
    """(queries int32[n, L] with the action span masked, target action ids int32[n, 35]) from generated
    episodes that the tiny run never saw (another seed), tokenized with the checkpoint's statistics."""
    d = types.SimpleNamespace(**policy.meta["config"]["data"])  # the run's training data section
    if d.source != "synthetic":
        raise SystemExit(f"--agreement builds held-out data for data.source='synthetic' runs; got {d.source!r}")
    episodes = generate_dataset(seed, max(n // 4, 8), image_size=d.image_size, num_steps=d.episode_steps)
    tok = [tokenize_episode(e, policy.vision.encode, policy.text.encode) for e in episodes]
    sampler = ExampleSampler(tok, {"*": policy.stats}, policy.space, policy.num_bins, d.action_horizon,
                             policy.layout_cfg.tu_frames)
    spec = spec_layout("po", policy.layout_cfg)
    layout = DecodeLayout.from_spec(spec)
    rng = np.random.default_rng(seed)
    rows = [serialize("po", sampler.sample("po", rng), spec, policy.space, num_bins=policy.num_bins).tokens
            for _ in range(n)]
    tokens = np.stack(rows)
    a = layout.span("action")
    targets = tokens[:, a.slice].copy()
    tokens[:, a.slice] = policy.space.mask_id
    return layout, tokens, targets


def agreement_run(args) -> None:
    policy = Policy.load(args.agreement, composition="action_only")
    layout, tokens, targets = heldout_po(policy, args.examples, args.seed)
    bb = policy.composer.backbone
    emit(kind="agreement_setup", checkpoint=args.agreement, examples=int(tokens.shape[0]), tau=args.tau,
         num_bins=policy.num_bins, seq_len=layout.length)
    presets = {"base": SpanSchedule("base", tokens_per_step=1), "bl7": SpanSchedule("threshold", tau=args.tau, block_len=7),
               "bl35": SpanSchedule("threshold", tau=args.tau, block_len=35)}
    a = layout.span("action")
    for name in args.schedules.split(","):
        out = {}
        for cache in ("none", "prefix"):
            dec = make_decoder(bb, layout, policy.space, DecodeSettings(action=presets[name], cache=cache,
                                                                         refresh_window=args.refresh_window),
                               num_bins=policy.num_bins)
            r = dec(policy.params, jnp.asarray(tokens), jax.random.key(0))
            out[cache] = (np.asarray(r.tokens)[:, a.slice], float(np.mean(np.asarray(r.evals))))
        for cache, (dec_tok, evals) in out.items():
            f = action_fidelity(dec_tok, targets, action_start=policy.space.action_start, num_bins=policy.num_bins)
            emit(kind="fidelity", schedule=name, cache=cache, evals_per_chunk=evals, **f)
        agree = action_fidelity(out["prefix"][0], out["none"][0], action_start=policy.space.action_start,
                                num_bins=policy.num_bins)
        emit(kind="cache_agreement", schedule=name, refresh_window=args.refresh_window,
             token_agreement=agree["token_acc"], action_mae=agree["action_mae"])


def _context_attention(text: str) -> str:
    """--context-attention: auto, xla, pallas or pallas:<blocks> (checked when parsed, not at compile)."""
    try:
        return check_context_attention(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="tiny", choices=list(model_lib.PRESETS))
    p.add_argument("--dtype", default="float32", choices=["float32", "bfloat16", "float16"])
    p.add_argument("--context", type=int, default=256, help="visible tokens of the query (2048 in the paper)")
    p.add_argument("--chunk", type=int, default=35)
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--num-bins", type=int, default=32)
    p.add_argument("--tau", type=float, default=0.9)
    p.add_argument("--schedules", default="base,bl7,bl35")
    p.add_argument("--cache", default="both", choices=["both", "none", "prefix"])
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--attention", default=None, choices=[None, "xla", "cudnn"],
                   help="full-forward attention (default: cudnn on GPU in bf16, else xla)")
    p.add_argument("--fixed-k", default=None, metavar="K,K,...",
                   help="tokens per step of the fixed-evaluation programs (default: chunk, chunk/2, 7, 1)")
    p.add_argument("--profile", default=None, metavar="DIR",
                   help="also trace 2 calls of every timed decode program into DIR/<label> and print a "
                        "kernel-time summary (kind=profile)")
    p.add_argument("--context-attention", default="auto", type=_context_attention,
                   help="attention of the cached steps (35 queries x context keys): auto (Policy's default: "
                        "backbone.cached_step_attention), xla, or pallas[:block_k x splits x warps x stages], "
                        "e.g. pallas:64x2x4x2")
    p.add_argument("--evals", default="35,5.14,1.73", help="evaluation counts to report latency at")
    p.add_argument("--matmul-tflops", type=float, default=None, help="skip measuring the matmul rate")
    p.add_argument("--bandwidth-gbs", type=float, default=None, help="skip measuring the bandwidth")
    p.add_argument("--matmul-n", type=int, default=None)
    p.add_argument("--bandwidth-mib", type=int, default=None)
    p.add_argument("--sections", default="decode,fixed",
                   help="decode: the schedules as configured; fixed: k tokens per step (1/2/5/35 evals) + fit")
    p.add_argument("--compile-cache", default=None, help="persistent XLA compilation cache directory")
    p.add_argument("--agreement", default=None, metavar="CHECKPOINT",
                   help="instead of timing, compare cache vs no-cache decoding on held-out chunks")
    p.add_argument("--examples", type=int, default=64)
    p.add_argument("--seed", type=int, default=12345)
    p.add_argument("--refresh-window", type=int, default=0)
    args = p.parse_args(argv)
    if args.compile_cache:
        jax.config.update("jax_compilation_cache_dir", os.path.abspath(args.compile_cache))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    gpu = jax.default_backend() == "gpu"
    args.matmul_n = args.matmul_n or (8192 if gpu else 1024)
    args.bandwidth_mib = args.bandwidth_mib or (2048 if gpu else 256)
    if args.agreement:
        agreement_run(args)
    else:
        latency_run(args)


if __name__ == "__main__":
    main()
