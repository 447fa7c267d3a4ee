"""A forward that returns hidden states for a few rows only (`forward_with_kv(out_rows=)`) skips the last
layer's output projection and MLP on every other row. It must give exactly those rows of the full
forward, and the same K/V, scanned or unrolled, with padding masks, in both weight layouts. Backbones
whose forward has no row restriction (fakes, `model_backbone`) are sliced by `Backbone.hidden_at`."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dynin_jax import model as model_lib
from dynin_jax.inference import fused_decode_params
from dynin_jax.inference.backbone import Backbone

from inference_fakes import PO_GOAL, SPACE, po_goal_query

CFG = model_lib.ModelConfig.tiny(SPACE.total, init_std=0.15)


@pytest.fixture(scope="module")
def model():
    graphdef, params = model_lib.init(CFG, jax.random.key(1))
    return graphdef, params


def _graphdef(scan: bool):
    return model_lib.init(dataclasses.replace(CFG, scan_layers=scan), jax.random.key(1))[0]


@pytest.mark.parametrize("scan", [True, False])
@pytest.mark.parametrize("fused", [False, True])
def test_out_rows_equal_the_full_forwards_rows(model, scan, fused):
    _, params = model
    graphdef = _graphdef(scan)
    tokens = jnp.asarray(po_goal_query(2, seed=4))
    valid = jnp.asarray(np.arange(PO_GOAL.length)[None].repeat(2, 0) < PO_GOAL.length - np.array([[0], [5]]))
    kw = {}
    if fused:
        f = fused_decode_params(params)
        params, kw = f["state"], {"layers": f["layers"]}
    want_h, want_kv = jax.jit(lambda t, v: model_lib.forward_with_kv(graphdef, params, t, v, **kw))(tokens, valid)
    rows = np.array([3, 40, 41, 42, 7, PO_GOAL.length - 1])  # any order, a row past the valid ones too
    h, kv = jax.jit(lambda t, v: model_lib.forward_with_kv(graphdef, params, t, v, out_rows=rows, **kw))(tokens, valid)
    assert h.shape == (2, rows.size, CFG.d_model)
    np.testing.assert_allclose(h, want_h[:, rows], atol=2e-5)
    np.testing.assert_allclose(kv.k, want_kv.k, atol=1e-6)
    np.testing.assert_allclose(kv.v, want_kv.v, atol=1e-6)


def test_fakes_without_rows_are_sliced_by_hidden_at():
    seen = {}

    def forward(p, t):
        seen["shape"] = t.shape
        return jnp.arange(t.shape[1], dtype=jnp.float32)[None, :, None] * jnp.ones((t.shape[0], 1, 2))

    bb = Backbone(forward=forward, head=None)
    h = bb.hidden_at(None, jnp.zeros((2, 6), jnp.int32), np.array([4, 1]))
    np.testing.assert_array_equal(h[0, :, 0], [4.0, 1.0])
    assert seen["shape"] == (2, 6)


@pytest.mark.parametrize("rows", [np.array([], int), np.array([0, 86]), np.array([[1, 2]]), np.array([-1])])
def test_bad_out_rows_are_named(model, rows):
    graphdef, params = model
    with pytest.raises(ValueError, match="out_rows must be a non-empty 1-D array of row indices in \\[0, 86\\)"):
        model_lib.forward_with_kv(graphdef, params, jnp.asarray(po_goal_query(1)), out_rows=rows)
