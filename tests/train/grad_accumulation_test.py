"""The jitted gradient function adds its request's weighted gradient into a donated running sum."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks.common import layout_for_seq, random_batch
from dynin_jax import model as model_lib
from dynin_jax.objectives import Objective, make_layouts, target_vocab_range
from dynin_jax.tokens import TokenSpace
from dynin_jax.train.step import LossSettings, make_grad_fn, request_loss, without_full_attn_mask, zero_grads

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


def test_head_gradient_lands_only_in_the_target_vocabulary_slice(setup):
    """The loss reads head/kernel[:, vs:ve] alone: outside it the sum's head columns stay as they were,
    inside they gain the reference gradient."""
    graphdef, params, layout, batch, fn = setup
    vs, ve = target_vocab_range(layout, SPACE, SETTINGS.num_bins)
    assert 0 < vs < ve < SPACE.total  # the slice is a strict part of the head
    key = jax.random.key(11)
    start = jax.tree.map(lambda x: jnp.asarray(np.random.default_rng(0).normal(size=x.shape), x.dtype), params)
    start_head = np.asarray(start["head"]["kernel"].get_value()).copy()
    out, _ = fn(params, start, batch, key, np.int32(1), np.int32(2), np.float32(1.0))
    ref_head = np.asarray(reference_grads(graphdef, params, layout, batch, key, 1, 2, 1.0)["head"]["kernel"].get_value())
    head = np.asarray(out["head"]["kernel"].get_value())
    np.testing.assert_array_equal(head[:, :vs], start_head[:, :vs])
    np.testing.assert_array_equal(head[:, ve:], start_head[:, ve:])
    np.testing.assert_allclose(head[:, vs:ve], start_head[:, vs:ve] + ref_head[:, vs:ve], rtol=1e-5, atol=1e-6)
    assert np.abs(ref_head[:, vs:ve]).max() > 0 and not ref_head[:, :vs].any() and not ref_head[:, ve:].any()


def test_head_sum_is_updated_by_a_slice_write_not_a_full_add(setup):
    """The head leaf of the new sum comes from a dynamic_update_slice of the donated sum, so XLA
    writes the target columns in place instead of reading and writing the whole [D, V] matrix."""
    graphdef, params, layout, batch, fn = setup
    jaxpr = jax.make_jaxpr(fn)(params, params, batch, jax.random.key(0), np.int32(0), np.int32(0),
                               np.float32(1.0))
    inner = jaxpr.jaxpr.eqns[0].params["jaxpr"].jaxpr  # the pjit of the jitted function
    producers = {v: e for e in inner.eqns for v in e.outvars}
    paths = [model_lib.param_path(p) for p, _ in jax.tree_util.tree_flatten_with_path(params)[0]]
    head_out = inner.outvars[paths.index("head/kernel")]
    assert producers[head_out].primitive.name == "dynamic_update_slice"


def test_a_batch_without_attn_mask_is_attended_everywhere(setup):
    graphdef, params, layout, batch, fn = setup
    assert batch["attn_mask"].all()
    key = jax.random.key(13)
    args = (key, np.int32(0), np.int32(0), np.float32(1.0))
    with_mask, m1 = fn(params, zero_grads()(params), batch, *args)
    without, m2 = fn(params, zero_grads()(params), without_full_attn_mask(batch), *args)
    np.testing.assert_allclose(float(m1["loss"]), float(m2["loss"]), rtol=1e-6)
    for a, b in zip(jax.tree.leaves(with_mask), jax.tree.leaves(without)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-7)


def test_the_mask_is_dropped_only_when_every_process_has_it_all_true(setup):
    batch = setup[3]
    assert "attn_mask" not in without_full_attn_mask(batch)
    assert set(without_full_attn_mask(batch)) == set(batch) - {"attn_mask"}
    hidden = dict(batch, attn_mask=batch["attn_mask"].copy())
    hidden["attn_mask"][1, -3:] = False
    assert without_full_attn_mask(hidden) is hidden
    seen = []
    agree_no = lambda local: seen.append(local) or False  # noqa: E731  (another process has a hidden span)
    assert without_full_attn_mask(batch, agree_no) is batch and seen == [True]
    assert "attn_mask" not in without_full_attn_mask(batch, lambda local: local)
