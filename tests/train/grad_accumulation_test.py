"""The jitted gradient function adds its request's weighted gradient into a donated running sum."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks.common import layout_for_seq, random_batch
from dynin_jax import model as model_lib
from dynin_jax.objectives import Objective, make_layouts
from dynin_jax.tokens import TokenSpace
from dynin_jax.train.step import LossSettings, make_grad_fn, request_loss, zero_grads

SPACE = TokenSpace.tiny()
SETTINGS = LossSettings(num_bins=16, bin_mae_beta=0.2, mask_eps=1e-3)


@pytest.fixture(scope="module")
def setup():
    cfg = model_lib.ModelConfig.preset("tiny", SPACE.total, dtype="float32", attention_impl="xla")
    graphdef, params = model_lib.init(cfg, jax.random.key(0))
    lcfg = layout_for_seq(96, instruction_len=8, action_len=7)
    layouts = make_layouts(lcfg)
    batch = random_batch(Objective.PO, layouts, lcfg, SPACE, 16, batch=2, seed=1)
    fn = make_grad_fn(graphdef, layouts[Objective.PO], SPACE, SETTINGS)
    return graphdef, params, layouts[Objective.PO], batch, fn


def reference_grads(graphdef, params, layout, batch, key, micro_step, request, weight):
    """jax.grad of weight x request_loss under the key derivation the docstring states."""
    k = jax.random.fold_in(jax.random.fold_in(key, micro_step), request)
    return jax.grad(lambda p: weight * request_loss(graphdef, p, batch, k, layout, SPACE, SETTINGS)[0])(params)


def test_adds_the_weighted_gradient_into_the_sum_in_place(setup):
    graphdef, params, layout, batch, fn = setup
    key = jax.random.key(5)
    start = jax.tree.map(lambda x: jnp.full_like(x, 0.25), params)
    start_leaves = jax.tree.leaves(start)
    out, metrics = fn(params, start, batch, key, np.int32(3), np.int32(1), np.float32(0.5))
    ref = reference_grads(graphdef, params, layout, batch, key, 3, 1, 0.5)
    for o, r in zip(jax.tree.leaves(out), jax.tree.leaves(ref)):
        np.testing.assert_allclose(np.asarray(o), 0.25 + np.asarray(r), rtol=1e-5, atol=1e-6)
    assert all(x.is_deleted() for x in start_leaves), "the running sum was not donated"
    assert np.isfinite(float(metrics["loss"]))


def test_sum_over_requests_equals_the_sum_of_their_gradients(setup):
    graphdef, params, layout, batch, fn = setup
    key = jax.random.key(7)
    acc = zero_grads()(params)
    for r, w in enumerate((0.25, 0.75)):
        acc, _ = fn(params, acc, batch, key, np.int32(2), np.int32(r), np.float32(w))
    refs = [reference_grads(graphdef, params, layout, batch, key, 2, r, w) for r, w in enumerate((0.25, 0.75))]
    total = jax.tree.map(lambda a, b: np.asarray(a) + np.asarray(b), *refs)
    nonzero = 0
    for o, r in zip(jax.tree.leaves(acc), jax.tree.leaves(total)):
        np.testing.assert_allclose(np.asarray(o), r, rtol=1e-5, atol=1e-6)
        nonzero += int(np.abs(r).max() > 0)
    assert nonzero >= len(jax.tree.leaves(total)) - 1  # the gradients are not trivially zero
