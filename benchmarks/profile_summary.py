"""Where does a jitted program spend its device time? Trace it and sum kernel time by op and category.

Uses JAX's own profiler (`jax.profiler.trace`) and reads the trace back with `jax.profiler.ProfileData`,
so no TensorBoard or xprof install is needed. On a GPU the kernels are the events of the device plane's
stream lines; on CPU the XLA ops of the host plane's XLA threads stand in (good enough for tests).

    from benchmarks.profile_summary import trace_calls, summarize
    path = trace_calls(lambda: jax.block_until_ready(step()), "runs/prof/decode", calls=3)
    print(summarize(path, calls=3))

    python benchmarks/profile_summary.py runs/prof/decode            # summary of a saved trace

The summary is a dict: total device ms per call, ms per call by category (gemm, attention, copy,
reduce/elementwise fusion, other) and the top ops.
"""

from __future__ import annotations

import argparse
import collections
import glob
import json
import os
import re
from typing import Callable

CATEGORIES = (  # first match wins; op names are XLA's (fusions, custom calls) or CUDA kernel names
    ("attention", re.compile(r"cudnn|fmha|flash|attention", re.I)),
    ("gemm", re.compile(r"gemm|cublas|matmul|dot|xmma|cutlass|nvjet|gemv", re.I)),
    ("copy", re.compile(r"copy|memcpy|memset|transpose|dynamic[-_]update[-_]slice|dynamic[-_]slice|concatenate",
                        re.I)),
    ("fusion", re.compile(r"fusion|loop_|input_|reduce|broadcast|add|multiply|convert|select", re.I)),
)


def category(name: str) -> str:
    for cat, pat in CATEGORIES:
        if pat.search(name):
            return cat
    return "other"


def trace_calls(fn: Callable[[], object], logdir: str, calls: int = 3) -> str:
    """Run `fn` (already compiled and warm) `calls` times under the profiler -> path of the .xplane.pb."""
    import jax

    os.makedirs(logdir, exist_ok=True)
    with jax.profiler.trace(logdir):
        for _ in range(calls):
            jax.block_until_ready(fn())
    return latest_trace(logdir)


def latest_trace(logdir: str) -> str:
    paths = sorted(glob.glob(os.path.join(logdir, "**", "*.xplane.pb"), recursive=True), key=os.path.getmtime)
    if not paths:
        raise FileNotFoundError(f"no *.xplane.pb under {logdir!r} (was it written by jax.profiler.trace?)")
    return paths[-1]


def _device_events(pd):
    """(name, duration_ns) of the kernel-level events: GPU stream lines, else CPU XLA threads."""
    gpus = [p for p in pd.planes if p.name.startswith("/device:GPU")]
    if gpus:
        for plane in gpus[:1]:  # one device is what the benchmarks time
            for line in plane.lines:
                # "Stream #N(...)" lines hold the kernels; the "XLA Ops"/"XLA Modules" lines overlap them
                if line.name.startswith("Stream"):
                    for ev in line.events:
                        yield ev.name, ev.duration_ns
        return
    host = pd.find_plane_with_name("/host:CPU")
    if host is None:
        return
    for line in host.lines:
        if line.name.startswith("tf_XLA"):
            for ev in line.events:
                if ev.duration_ns > 0 and not ev.name.startswith(("ThreadpoolListener", "end: ")):
                    yield ev.name, ev.duration_ns


def summarize(path, calls: int = 1, top: int = 25) -> dict:
    """Kernel time per call of a trace: `path` is a .xplane.pb, a directory holding one, or a ProfileData."""
    from jax.profiler import ProfileData

    if isinstance(path, ProfileData):
        pd, path = path, "<ProfileData>"
    else:
        if os.path.isdir(path):
            path = latest_trace(path)
        if not os.path.isfile(path):
            raise FileNotFoundError(f"trace {path!r} does not exist")
        pd = ProfileData.from_file(path)
    by_op: dict[str, list[float]] = collections.defaultdict(lambda: [0.0, 0])
    for name, dur_ns in _device_events(pd):
        rec = by_op[name]
        rec[0] += dur_ns / 1e6
        rec[1] += 1
    if not by_op:
        raise ValueError(f"{path}: no device or XLA-thread events in the trace")
    by_cat: dict[str, float] = collections.defaultdict(float)
    for name, (ms, _) in by_op.items():
        by_cat[category(name)] += ms
    total = sum(ms for ms, _ in by_op.values())
    ops = sorted(by_op.items(), key=lambda kv: -kv[1][0])[:top]
    return {"trace": path, "calls": calls, "device_ms_per_call": total / calls,
            "ms_per_call_by_category": {k: v / calls for k, v in sorted(by_cat.items(), key=lambda kv: -kv[1])},
            "top_ops": [{"name": n[:160], "category": category(n), "ms_per_call": ms / calls,
                         "count_per_call": cnt / calls} for n, (ms, cnt) in ops]}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("path", help="a .xplane.pb or a directory written by jax.profiler.trace")
    p.add_argument("--calls", type=int, default=1, help="how many calls the trace holds (to report per call)")
    p.add_argument("--top", type=int, default=25)
    args = p.parse_args(argv)
    print(json.dumps(summarize(args.path, args.calls, args.top), indent=1))


if __name__ == "__main__":
    main()
