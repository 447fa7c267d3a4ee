"""benchmarks/profile_summary.py: kernel-time sums from a hand-made GPU trace and from a real CPU trace."""

import jax
import jax.numpy as jnp
import pytest
from jax.profiler import ProfileData

from benchmarks.profile_summary import category, summarize, trace_calls

GPU_TRACE = """
planes { id: 1 name: "/device:GPU:0"
  lines { id: 1 name: "Stream #13(Compute)"
    events { metadata_id: 1 offset_ps: 0 duration_ps: 2000000000 }
    events { metadata_id: 2 offset_ps: 3000000000 duration_ps: 500000000 }
    events { metadata_id: 1 offset_ps: 4000000000 duration_ps: 1000000000 }
    events { metadata_id: 3 offset_ps: 6000000000 duration_ps: 250000000 } }
  lines { id: 2 name: "XLA Ops"
    events { metadata_id: 1 offset_ps: 0 duration_ps: 2000000000 } }
  event_metadata { key: 1 value { id: 1 name: "nvjet_tst_128x64_gemm" } }
  event_metadata { key: 2 value { id: 2 name: "loop_add_fusion" } }
  event_metadata { key: 3 value { id: 3 name: "cudnn_flash_fprop" } } }
planes { id: 2 name: "/device:GPU:1"
  lines { id: 1 name: "Stream #1" events { metadata_id: 1 offset_ps: 0 duration_ps: 9000000000 } }
  event_metadata { key: 1 value { id: 1 name: "nvjet_other_device" } } }
"""


def test_categories_of_known_kernel_names():
    assert category("nvjet_tst_64x8_64x16_4x1_v_bz_TNT") == "gemm"
    assert category("sm90_xmma_gemm_bf16bf16") == "gemm"
    assert category("cudnn_generated_fort_native_sdpa") == "attention"
    assert category("copy_fusion.3") == "copy"
    assert category("dynamic_update_slice_fusion") == "copy"
    assert category("loop_multiply_fusion") == "fusion"
    assert category("some_kernel") == "other"


def test_summary_of_a_hand_made_gpu_trace():
    # only stream lines of the first GPU count: 2 + 1 ms gemm, 0.5 ms fusion, 0.25 ms attention, over 2 calls
    s = summarize(ProfileData.from_text_proto(GPU_TRACE), calls=2)
    assert s["device_ms_per_call"] == pytest.approx(3.75 / 2)
    assert s["ms_per_call_by_category"] == pytest.approx({"gemm": 1.5, "fusion": 0.25, "attention": 0.125})
    top = s["top_ops"][0]
    assert top["name"] == "nvjet_tst_128x64_gemm" and top["count_per_call"] == 1.0
    assert top["ms_per_call"] == pytest.approx(1.5)


def test_real_cpu_trace_round_trip(tmp_path):
    f = jax.jit(lambda a: jnp.tanh(a @ a).sum())
    a = jnp.ones((128, 128))
    f(a).block_until_ready()
    path = trace_calls(lambda: f(a), str(tmp_path / "trace"), calls=2)
    s = summarize(str(tmp_path / "trace"), calls=2)
    assert s["trace"] == path and s["device_ms_per_call"] > 0
    assert s["top_ops"] and all(op["ms_per_call"] > 0 for op in s["top_ops"])


def test_missing_trace_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="no \\*.xplane.pb under"):
        summarize(str(tmp_path))
    with pytest.raises(FileNotFoundError, match="does not exist"):
        summarize(str(tmp_path / "x.xplane.pb"))
