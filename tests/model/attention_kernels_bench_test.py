"""benchmarks/attention_kernels.py on CPU: one JSON line per implementation, agreement measured against the first."""

import json

import numpy as np

from benchmarks.attention_kernels import main


def test_lines_per_implementation_with_agreement_and_a_clear_error(capsys):
    main(["--impls", "xla,xla_masked,cudnn_sideways", "--batch", "1", "--seq", "16", "--heads", "2",
          "--head-dim", "8", "--dtype", "float32", "--repeats", "1"])
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.startswith("{")]
    assert [r["impl"] for r in rows] == ["xla", "xla_masked", "cudnn_sideways"]
    first, masked, bad = rows
    assert first["rel_diff_vs_first"] == {"out": 0.0, "dq": 0.0, "dk": 0.0, "dv": 0.0}
    # an all-True mask changes nothing, but the comparison is real: its numbers are finite and tiny, not absent
    assert all(0.0 <= d < 1e-5 for d in masked["rel_diff_vs_first"].values())
    for r in (first, masked):
        assert r["fwd_ms"] > 0 and r["fwd_bwd_ms"] > 0 and np.isfinite(r["fwd_bwd_tflops"])
        assert r["seq"] == 16 and r["heads"] == 2
    assert "unknown implementation 'cudnn_sideways'" in bad["error"]
