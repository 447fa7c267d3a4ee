"""benchmarks/cache_layout.py: both cache layouts compute the same attention (a numpy softmax), and XLA's
softmax path needs fewer transposes of a heads-first cache in the compiled step."""

import json

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import cache_layout as cl


def _numpy_attention(q, k, v, kc, vc):
    keys, values = np.concatenate([kc, k], 1), np.concatenate([vc, v], 1)   # [B, C+T, N, H]
    s = np.einsum("btnh,bsnh->bnts", q, keys) / np.sqrt(q.shape[-1])
    p = np.exp(s - s.max(-1, keepdims=True))
    p /= p.sum(-1, keepdims=True)
    return np.einsum("bnts,bsnh->btnh", p, values)


def test_both_layouts_equal_a_numpy_softmax_and_heads_first_transposes_less():
    rng = np.random.default_rng(0)
    q, k, v = (rng.normal(size=(2, 5, 3, 8)) for _ in range(3))
    kc, vc = (rng.normal(size=(2, 24, 3, 8)) for _ in range(2))
    want = _numpy_attention(q, k, v, kc, vc)
    j = lambda *a: [jnp.asarray(x, jnp.float32) for x in a]  # noqa: E731
    old = cl.positions_first(*j(q, k, v, kc, vc))
    new = cl.heads_first(*j(q, k, v, kc.swapaxes(1, 2), vc.swapaxes(1, 2)))
    np.testing.assert_allclose(np.asarray(old), want, atol=1e-5)
    np.testing.assert_allclose(np.asarray(new), want, atol=1e-5)
    size = 2 * 24 * 3 * 8
    n_old = cl.cache_transposes(jax.jit(cl.positions_first).lower(*j(q, k, v, kc, vc)).compile(), size)
    n_new = cl.cache_transposes(
        jax.jit(cl.heads_first).lower(*j(q, k, v, kc.swapaxes(1, 2), vc.swapaxes(1, 2))).compile(), size)
    assert n_new < n_old


def test_main_prints_both_layouts_and_their_agreement(capsys):
    cl.main(["--queries", "3", "--context", "16", "--heads", "2", "--head-dim", "4", "--repeats", "1"])
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert [x["kind"] for x in lines] == ["setup", "cache_layout", "cache_layout", "agreement"]
    assert lines[0]["cache_mb_per_layer"] == 2 * 16 * 2 * 4 * 4 / 1e6
    assert all(x["ms"] > 0 for x in lines[1:3]) and lines[3]["max_abs_diff"] < 1e-5
