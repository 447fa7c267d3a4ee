"""GPU launch flags: appended once, user flags win, nothing on CPU-only processes."""

import os

from dynin_jax.train import launch


def test_flags_appended_and_user_flags_win(monkeypatch):
    monkeypatch.setattr(launch, "gpu_present", lambda: True)
    monkeypatch.setenv("XLA_FLAGS", "--xla_gpu_enable_pipelined_all_gather=false --foo=1")
    assert launch.set_gpu_xla_flags()
    flags = os.environ["XLA_FLAGS"].split()
    assert "--xla_gpu_enable_pipelined_all_gather=false" in flags
    assert "--xla_gpu_enable_pipelined_all_gather=true" not in flags
    assert not any("triton_gemm" in f for f in flags)  # XLA's default (on) measured faster
    assert "--xla_gpu_enable_latency_hiding_scheduler=true" in flags and "--foo=1" in flags
    launch.set_gpu_xla_flags()
    assert len(os.environ["XLA_FLAGS"].split()) == len(flags)


def test_no_flags_without_gpu(monkeypatch):
    monkeypatch.setenv("JAX_PLATFORMS", "cpu")
    monkeypatch.setenv("XLA_FLAGS", "--x=1")
    assert not launch.set_gpu_xla_flags()
    assert os.environ["XLA_FLAGS"] == "--x=1"
