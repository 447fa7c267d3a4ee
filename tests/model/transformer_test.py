"""Tiny-preset forward against an independent numpy forward, plus API properties of the pure functions."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from dynin_jax.model import (PARAM_PATHS, ModelConfig, abstract_params, apply, count_params, final_hidden, init,
                             param_logical_axes, project_logits)
from llada_numpy_ref import np_forward

VOCAB = 800
B, L = 3, 12
# Larger init than default so that attention is far from uniform and RoPE / masking errors show.
CFG = ModelConfig.tiny(VOCAB, init_std=0.15)

_apply = jax.jit(apply, static_argnums=0, static_argnames=("return_logits", "return_hidden"))


def _randomise_norms(params, key):
    """Norm scales start at ones; make them random so the weight multiply is exercised."""
    pure = nnx.to_pure_dict(params)
    ks = jax.random.split(key, 3)
    for k, (a, b) in zip(ks, [("blocks", "attn_norm"), ("blocks", "ff_norm"), (None, "ln_f")]):
        node = pure[a][b] if a else pure[b]
        node["scale"] = 1.0 + 0.3 * jax.random.normal(k, node["scale"].shape)
    nnx.replace_by_pure_dict(params, pure)
    return params


@pytest.fixture(scope="module")
def model():
    graphdef, params = init(CFG, jax.random.key(0))
    return graphdef, _randomise_norms(params, jax.random.key(1))


@pytest.fixture(scope="module")
def batch():
    rng = np.random.default_rng(0)
    tokens = rng.integers(0, VOCAB, (B, L)).astype(np.int32)
    valid = np.ones((B, L), bool)
    valid[1, 8:] = False       # right padding
    valid[2, 3:5] = False      # a hole (XLA path takes any mask)
    valid[2, -1] = False
    return tokens, valid


@pytest.fixture(scope="module")
def logits_scan(model, batch):
    graphdef, params = model
    return np.asarray(_apply(graphdef, params, *batch))


def test_param_tree_is_the_contract(model):
    _, params = model
    flat = {"/".join(k): v.shape for k, v in _flatten(nnx.to_pure_dict(params))}
    Lr, D, A, F, V = CFG.n_layers, CFG.d_model, CFG.qkv_width, CFG.mlp_hidden, VOCAB
    assert flat == {
        "wte/embedding": (V, D), "blocks/attn_norm/scale": (Lr, D), "blocks/q_proj/kernel": (Lr, D, A),
        "blocks/k_proj/kernel": (Lr, D, A), "blocks/v_proj/kernel": (Lr, D, A),
        "blocks/attn_out/kernel": (Lr, A, D), "blocks/ff_norm/scale": (Lr, D),
        "blocks/ff_proj/kernel": (Lr, D, F), "blocks/up_proj/kernel": (Lr, D, F),
        "blocks/ff_out/kernel": (Lr, F, D), "ln_f/scale": (D,), "head/kernel": (D, V)}
    assert set(flat) == set(PARAM_PATHS)
    assert count_params(params) == CFG.num_params()
    # same tree with the loop forward
    _, params_loop = init(CFG.replace(scan_layers=False), jax.random.key(0))
    assert jax.tree.structure(params_loop) == jax.tree.structure(params)


def _flatten(d, prefix=()):
    for k, v in d.items():
        if isinstance(v, dict):
            yield from _flatten(v, prefix + (k,))
        else:
            yield prefix + (k,), v


def test_init_deterministic_and_distribution():
    _, p1 = init(CFG, jax.random.key(3))
    _, p2 = init(CFG, jax.random.key(3))
    _, p3 = init(CFG, jax.random.key(4))
    q1, q2, q3 = (nnx.to_pure_dict(p) for p in (p1, p2, p3))
    np.testing.assert_array_equal(q1["head"]["kernel"], q2["head"]["kernel"])
    assert not np.allclose(q1["head"]["kernel"], q3["head"]["kernel"])
    np.testing.assert_array_equal(q1["ln_f"]["scale"], np.ones(CFG.d_model))
    assert abs(float(np.std(q1["blocks"]["ff_proj"]["kernel"])) - CFG.init_std) < 0.01
    assert not np.allclose(q1["blocks"]["q_proj"]["kernel"], q1["blocks"]["k_proj"]["kernel"])


def test_forward_matches_numpy(model, batch, logits_scan):
    _, params = model
    tokens, valid = batch
    ref, _ = np_forward(nnx.to_pure_dict(params), tokens, valid, CFG)
    assert logits_scan.dtype == np.float32 and logits_scan.shape == (B, L, VOCAB)
    err = np.abs(logits_scan - ref)[valid].max()
    assert err < 1e-4, err
    assert np.abs(ref).max() > 1.0  # the check is not vacuous: logits are O(1)


def test_scan_and_loop_agree(model, batch, logits_scan):
    graphdef, params = model
    gd_loop, _ = init(CFG.replace(scan_layers=False), jax.random.key(0))
    out = np.asarray(_apply(gd_loop, params, *batch))
    np.testing.assert_allclose(out, logits_scan, atol=1e-5, rtol=1e-5)


def _loss_fn(graphdef, params, tokens, valid, targets):
    logits = apply(graphdef, params, tokens, valid)
    logp = jax.nn.log_softmax(logits, axis=-1)
    nll = -jnp.take_along_axis(logp, targets[..., None], axis=-1)[..., 0]
    return jnp.sum(nll * valid) / jnp.sum(valid)


@pytest.mark.parametrize("policy,scan", [("full", True), ("minimal_with_context", False),
                                         ("minimal_with_attention", False)])
def test_remat_same_loss_and_grads(model, batch, policy, scan):
    graphdef, params = model
    tokens, valid = batch
    targets = np.roll(tokens, 1, axis=1)
    base = jax.jit(jax.value_and_grad(_loss_fn, argnums=1), static_argnums=0)
    loss0, g0 = base(graphdef, params, tokens, valid, targets)
    gd_remat, _ = init(CFG.replace(remat_policy=policy, scan_layers=scan), jax.random.key(0))
    fn = jax.value_and_grad(_loss_fn, argnums=1)
    jaxpr = str(jax.make_jaxpr(fn, static_argnums=0)(gd_remat, params, tokens, valid, targets))
    assert "checkpoint" in jaxpr or "remat" in jaxpr
    loss1, g1 = jax.jit(fn, static_argnums=0)(gd_remat, params, tokens, valid, targets)
    np.testing.assert_allclose(loss1, loss0, rtol=1e-6)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, atol=1e-5, rtol=1e-4), g1, g0)
    assert float(jnp.abs(nnx.to_pure_dict(g0)["blocks"]["q_proj"]["kernel"]).max()) > 0


def _remat_eqns(jaxpr):
    """The checkpoint equations of a jaxpr, nested ones included (sub-jaxprs found by duck typing, so
    no jax.core helper is needed)."""
    for eqn in jaxpr.eqns:
        if eqn.primitive.name in ("checkpoint", "remat", "remat2"):
            yield eqn
        for value in eqn.params.values():
            for item in value if isinstance(value, (tuple, list)) else (value,):
                sub = getattr(item, "jaxpr", item)
                if hasattr(sub, "eqns"):
                    yield from _remat_eqns(sub)


def test_rematerialised_layers_see_weights_already_cast(batch):
    """fp32 master weights, bf16 compute: the stacks are cast once before the layers, so no weight
    enters a rematerialised layer in fp32 (else its backward would cast it a second time)."""
    cfg = CFG.replace(dtype="bfloat16", remat_policy="minimal_with_attention", scan_layers=False)
    graphdef, params = init(cfg, jax.random.key(0))
    tokens, valid = batch
    jaxpr = jax.make_jaxpr(jax.grad(_loss_fn, argnums=1), static_argnums=0)(
        graphdef, params, tokens, valid, np.roll(tokens, 1, axis=1)).jaxpr
    eqns = list(_remat_eqns(jaxpr))
    assert len(eqns) == cfg.n_layers
    for eqn in eqns:  # one layer's weights: norm scales [D] and kernels [in, out] (cos/sin are [B, L, H])
        weights = [v.aval for v in eqn.invars if v.aval.ndim in (1, 2) and v.aval.dtype != jnp.bool_]
        assert len(weights) == 9 and all(a.dtype == jnp.bfloat16 for a in weights), weights


def test_project_logits_is_a_slice(model, batch, logits_scan):
    graphdef, params = model
    hidden = _apply(graphdef, params, *batch, return_logits=False, return_hidden=True)
    for a, b in [(0, VOCAB), (384, 640), (799, 800)]:
        part = np.asarray(project_logits(params, hidden, a, b))
        assert part.shape == (B, L, b - a) and part.dtype == np.float32
        np.testing.assert_allclose(part, logits_scan[..., a:b], atol=1e-5, rtol=1e-5)
    np.testing.assert_allclose(project_logits(nnx.to_pure_dict(params), hidden, 10, 20), logits_scan[..., 10:20],
                               atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="vocab_stop"):
        project_logits(params, hidden, 5, VOCAB + 1)


def test_return_hidden(model, batch, logits_scan):
    graphdef, params = model
    tokens, valid = batch
    logits, hidden = _apply(graphdef, params, tokens, valid, return_hidden=True)
    assert logits.shape == (B, L, VOCAB) and hidden.shape == (B, L, CFG.d_model)
    np.testing.assert_allclose(logits, logits_scan, atol=1e-5, rtol=1e-5)
    _, ref_hidden = np_forward(nnx.to_pure_dict(params), tokens, valid, CFG)
    assert np.abs(np.asarray(hidden) - ref_hidden)[valid].max() < 1e-4  # hidden is AFTER ln_f
    h2 = final_hidden(graphdef, params, tokens, valid)
    np.testing.assert_allclose(h2, hidden, atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="return_logits"):
        apply(graphdef, params, tokens, valid, return_logits=False)


def test_padding_invariance(model, batch, logits_scan):
    graphdef, params = model
    tokens, valid = batch
    other = np.where(valid, tokens, (tokens + 123) % VOCAB).astype(np.int32)
    assert (other != tokens).any()
    out = np.asarray(_apply(graphdef, params, other, valid))
    np.testing.assert_allclose(out[valid], logits_scan[valid], atol=1e-6)
    # ... and the pads do matter when they are not masked (the invariance is the mask's doing)
    unmasked = np.asarray(_apply(graphdef, params, other, np.ones_like(valid)))
    assert np.abs(unmasked[1, :8] - logits_scan[1, :8]).max() > 1e-3


def test_positions(model, batch, logits_scan):
    graphdef, params = model
    tokens, valid = batch
    pos = np.broadcast_to(np.arange(L, dtype=np.int32), (B, L))
    np.testing.assert_array_equal(np.asarray(_apply(graphdef, params, tokens, valid, positions=pos)), logits_scan)
    # RoPE scores depend only on position differences: a constant shift changes nothing ...
    shifted = np.asarray(_apply(graphdef, params, tokens, valid, positions=pos + 37))
    np.testing.assert_allclose(shifted[valid], logits_scan[valid], atol=1e-4)
    # ... while a permutation of positions does, matching numpy
    perm = np.ascontiguousarray(pos[:, ::-1])
    out = np.asarray(_apply(graphdef, params, tokens, valid, positions=perm))
    ref, _ = np_forward(nnx.to_pure_dict(params), tokens, valid, CFG, positions=perm)
    assert np.abs(out - ref)[valid].max() < 1e-4
    assert np.abs(out - logits_scan)[valid].max() > 1e-3


def test_bf16_compute(model, batch, logits_scan):
    _, params = model
    gd, _ = init(CFG.replace(dtype="bfloat16"), jax.random.key(0))
    logits, hidden = _apply(gd, params, *batch, return_hidden=True)
    assert logits.dtype == jnp.float32 and hidden.dtype == jnp.bfloat16
    valid = batch[1]
    err = np.abs(np.asarray(logits) - logits_scan)[valid]
    assert err.mean() < 0.1, err.mean()
    assert err.max() > 0  # it really ran in bf16


def test_no_mask_equals_all_valid(model, batch):
    graphdef, params = model
    tokens, _ = batch
    a = _apply(graphdef, params, tokens, None)
    b = _apply(graphdef, params, tokens, np.ones((B, L), bool))
    np.testing.assert_allclose(a, b, atol=1e-5, rtol=1e-5)


def test_input_errors(model):
    graphdef, params = model
    with pytest.raises(ValueError, match="attn_mask shape"):
        apply(graphdef, params, np.zeros((2, 4), np.int32), np.ones((2, 5), bool))
    with pytest.raises(ValueError, match="tokens must be int"):
        apply(graphdef, params, np.zeros((4,), np.int32))
    with pytest.raises(ValueError, match="max_seq_len"):
        gd, _ = init(CFG.replace(max_seq_len=4), jax.random.key(0))
        apply(gd, params, np.zeros((1, 5), np.int32))


def test_config_errors():
    with pytest.raises(ValueError, match="d_model"):
        ModelConfig.tiny(VOCAB, d_model=0)
    with pytest.raises(ValueError, match="n_heads"):
        ModelConfig.tiny(VOCAB, n_heads=-1)
    with pytest.raises(ValueError, match="vocab_size"):
        ModelConfig.tiny(0)
    with pytest.raises(ValueError, match="head_dim"):
        ModelConfig.tiny(VOCAB, head_dim=33)
    with pytest.raises(ValueError, match=r"unknown model preset 'tinny'.*did you mean 'tiny'"):
        ModelConfig.preset("tinny", VOCAB)
    with pytest.raises(ValueError, match="'8b'"):
        ModelConfig.preset("8B", VOCAB)
    with pytest.raises(ValueError, match="ModelConfig.dtype"):
        ModelConfig.tiny(VOCAB, dtype="bf16")
    with pytest.raises(ValueError, match="remat_policy.*did you mean 'full'"):
        ModelConfig.tiny(VOCAB, remat_policy="ful")
    with pytest.raises(ValueError, match="attention_impl"):
        ModelConfig.tiny(VOCAB, attention_impl="flash")
    with pytest.raises(ValueError, match="cudnn.*dtype"):
        ModelConfig.tiny(VOCAB, attention_impl="cudnn")
    with pytest.raises(ValueError, match="did you mean 'd_model'"):
        ModelConfig.tiny(VOCAB).replace(d_modle=64)
    ModelConfig.tiny(VOCAB, attention_impl="cudnn", dtype="bfloat16")  # valid


def test_d_model_may_differ_from_heads_times_head_dim():
    cfg = ModelConfig.tiny(VOCAB, d_model=96)  # q width stays 4 x 32 = 128, like a LLaDA Linear(D, N*H)
    _, abs_p = abstract_params(cfg)
    pure = nnx.to_pure_dict(abs_p)
    assert pure["blocks"]["q_proj"]["kernel"].shape == (cfg.n_layers, 96, 128)
    assert pure["blocks"]["attn_out"]["kernel"].shape == (cfg.n_layers, 128, 96)
    assert count_params(abs_p) == cfg.num_params()


def test_param_logical_axes(model):
    _, params = model
    axes = param_logical_axes(params)
    leaves = jax.tree.leaves(axes, is_leaf=lambda x: isinstance(x, tuple))
    assert len(leaves) == len(jax.tree.leaves(params))
    for ax, p in zip(leaves, jax.tree.leaves(params)):
        assert len(ax) == p.ndim
    pure_axes = param_logical_axes(nnx.to_pure_dict(params))
    assert pure_axes["wte"]["embedding"] == ("vocab", "embed")
    assert pure_axes["blocks"]["q_proj"]["kernel"] == ("layers", "embed", "heads")
    assert pure_axes["blocks"]["attn_out"]["kernel"] == ("layers", "heads", "embed")
    assert pure_axes["blocks"]["up_proj"]["kernel"] == ("layers", "embed", "mlp")
    assert pure_axes["blocks"]["ff_out"]["kernel"] == ("layers", "mlp", "embed")
    assert pure_axes["blocks"]["ff_norm"]["scale"] == ("layers", "embed")
    assert pure_axes["ln_f"]["scale"] == ("embed",)
    assert pure_axes["head"]["kernel"] == ("embed", "vocab")
    with pytest.raises(ValueError, match="unknown parameter path 'extra/w'"):
        param_logical_axes({"extra": {"w": np.zeros(3)}})


@pytest.mark.skipif(jax.default_backend() != "gpu", reason="cuDNN attention needs a GPU")
def test_cudnn_forward_matches_xla_with_right_padding(model):
    _, params = model
    rng = np.random.default_rng(5)
    tokens = rng.integers(0, VOCAB, (2, 64)).astype(np.int32)
    valid = np.ones((2, 64), bool)
    valid[1, 41:] = False  # cuDNN takes lengths: right padding only
    cfg = CFG.replace(dtype="bfloat16")
    gd_x, _ = init(cfg, jax.random.key(0))
    gd_c, _ = init(cfg.replace(attention_impl="cudnn"), jax.random.key(0))
    gd_32, _ = init(CFG, jax.random.key(0))
    with jax.default_matmul_precision("highest"):
        ref32 = np.asarray(_apply(gd_32, params, tokens, valid))
    xla = np.asarray(_apply(gd_x, params, tokens, valid))
    out = np.asarray(_apply(gd_c, params, tokens, valid))
    # On an H100 cuDNN and XLA bf16 differ by ~2.3 % of mean |logit| through 4 layers (bf16 rounding
    # in different places); the fair bound is that cuDNN is no further from fp32 than XLA's own bf16.
    err_c, err_x = np.abs(out - ref32)[valid], np.abs(xla - ref32)[valid]
    assert err_c.mean() <= 1.5 * err_x.mean() + 1e-3, (err_c.mean(), err_x.mean())
    assert err_c.max() < 0.1 * max(1.0, np.abs(ref32).max())
