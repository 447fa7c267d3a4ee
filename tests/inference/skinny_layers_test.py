"""benchmarks/skinny_layers.py: every weight layout computes the same chain (so timings compare like for like)."""

import json

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import skinny_layers as sk


def _weights(d=16, f=40, layers=3):
    sh = sk.shapes(d, f)
    ks = jax.random.split(jax.random.key(0), len(sk.MATS))
    return {m: jax.random.normal(k, (layers,) + sh[m], jnp.float32) * 0.1 for m, k in zip(sk.MATS, ks)}


def _numpy_chain(ws, h):
    silu = lambda x: x / (1 + np.exp(-x))  # noqa: E731
    h = np.asarray(h, np.float64)
    w = {k: np.asarray(v, np.float64) for k, v in ws.items()}
    for i in range(w["q"].shape[0]):
        a = (h @ w["q"][i] + h @ w["k"][i] + h @ w["v"][i]) @ w["o"][i]
        m = (silu(h @ w["gate"][i]) * (h @ w["up"][i])) @ w["down"][i]
        h = h + (a + m) * 0.01
    return h


def test_all_layouts_match_a_numpy_chain():
    ws = _weights()
    h = jax.random.normal(jax.random.key(1), (2, 5, 16), jnp.float32)
    want = _numpy_chain(ws, h)
    as_list = [{m: ws[m][i] for m in sk.MATS} for i in range(3)]
    got = {"list": sk.chain_list(as_list, h), "static": sk.chain_static(ws, h), "scan": sk.chain_scan(ws, h),
           "fused": sk.chain_fused_scan(sk.fuse(ws), h),
           "scan_in_loop_1": sk.in_loop(sk.chain_scan, 1)(ws, h),
           "pallas": sk.chain_pallas_scan(sk.SkinnyBlocks(8, 4, 2))(ws, h)}
    for name, out in got.items():
        np.testing.assert_allclose(np.asarray(out), want, rtol=1e-5, atol=1e-5, err_msg=name)
    two = sk.in_loop(sk.chain_fused_scan, 2)(sk.fuse(ws), h)
    np.testing.assert_allclose(np.asarray(two), _numpy_chain(ws, _numpy_chain(ws, h)), rtol=1e-5, atol=1e-5)


def test_main_prints_one_line_per_variant(capsys):
    sk.main(["--d", "16", "--f", "32", "--layers", "2", "--rows", "3", "--repeats", "1", "--loop-steps", "2",
             "--dtype", "float32"])
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert lines[0]["kind"] == "setup" and lines[0]["weight_gb"] == 2 * (4 * 16 * 16 + 3 * 16 * 32) * 4 / 1e9
    names = [x["variant"] for x in lines[1:]]
    assert names == [v + s for v in ("list", "stacked_static", "stacked_scan", "fused_scan") for s in ("", "_in_loop")]
    assert all(x["ms_per_step"] > 0 and x["achieved_gbs"] > 0 for x in lines[1:])


def test_pallas_variant_prints_one_line_per_tiling(capsys):
    sk.main(["--d", "16", "--f", "32", "--layers", "2", "--rows", "3", "--repeats", "1", "--loop-steps", "1",
             "--dtype", "float32", "--variants", "pallas_scan", "--pallas-blocks", "16x16,16x8x2,16x24"])
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines()][1:]
    assert [(x["variant"], x["blocks"]) for x in lines] == [
        (v, b) for b in ("16x16x1x4x3", "16x8x2x4x3", "16x24x1x4x3") for v in ("pallas_scan", "pallas_scan_in_loop")]
    assert all(x["ms_per_step"] > 0 for x in lines[:4])
    # a tiling that cannot compile is reported, not fatal
    assert all("block_k=24 must be a power of two" in x["error"] for x in lines[4:])
