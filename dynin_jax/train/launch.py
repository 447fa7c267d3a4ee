"""Process-level launch settings that must happen before JAX initialises (no jax import here)."""

from __future__ import annotations

import os
import shutil

# XLA GPU flags (reference/jax_stack.md: all accepted by jaxlib 0.11.2; XLA aborts on unknown flags,
# so only these). The latency-hiding scheduler overlaps FSDP collectives with compute. Triton GEMMs stay at
# XLA's default (on): turning them off, as MaxText's flag set does, slowed the 1b train step
# (benchmarks/RESULTS.md, issue 5).
GPU_XLA_FLAGS = (
    "--xla_gpu_enable_latency_hiding_scheduler=true",
    "--xla_gpu_enable_highest_priority_async_stream=true",
    "--xla_gpu_enable_pipelined_all_gather=true",
    "--xla_gpu_enable_pipelined_reduce_scatter=true",
    "--xla_gpu_enable_pipelined_all_reduce=true",
    "--xla_gpu_enable_while_loop_double_buffering=true",
)


def gpu_present() -> bool:
    """A cheap check that does not initialise JAX: an NVIDIA driver tool or device node exists."""
    if os.environ.get("JAX_PLATFORMS", "").lower() in ("cpu", "tpu"):
        return False
    return shutil.which("nvidia-smi") is not None or os.path.exists("/dev/nvidia0")


def set_gpu_xla_flags() -> bool:
    """Append the GPU flags to XLA_FLAGS (flags already set by the user win). Returns True if set."""
    if not gpu_present():
        return False
    current = os.environ.get("XLA_FLAGS", "")
    have = {f.split("=")[0] for f in current.split()}
    extra = [f for f in GPU_XLA_FLAGS if f.split("=")[0] not in have]
    os.environ["XLA_FLAGS"] = " ".join([current] + extra).strip()
    return True
