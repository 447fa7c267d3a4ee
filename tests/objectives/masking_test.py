"""Target-only corruption: block masking for actions, iid masking with the at-least-one rule."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dynin_jax.objectives import LayoutConfig, Objective, corrupt, make_layouts, sample_rho
from dynin_jax.objectives.masking import block_mask, iid_mask
from dynin_jax.tokens import TokenSpace

SPACE = TokenSpace.tiny()
MASK = SPACE.mask_id
CFG = LayoutConfig(image_tokens=16, instruction_len=5, action_len=35)
LAYOUTS = make_layouts(CFG)


@functools.lru_cache(maxsize=None)
def jitted(objective):
    return jax.jit(functools.partial(corrupt, layout=LAYOUTS[objective], mask_id=MASK))


def clean_tokens(objective, batch, seed=0):
    """Random non-mask ids; the exact block does not matter to corruption."""
    rng = np.random.default_rng(seed)
    return jnp.asarray(rng.integers(0, MASK, (batch, LAYOUTS[objective].length)), jnp.int32)


def check_target_only(tokens, out, layout):
    tok, corrupted, loss = map(np.asarray, (tokens, out.tokens, out.loss_mask))
    outside = np.ones(layout.length, bool)
    outside[layout.target_slice] = False
    assert not loss[:, outside].any()
    np.testing.assert_array_equal(corrupted[:, outside], tok[:, outside])
    np.testing.assert_array_equal(loss, corrupted == MASK)  # clean tokens hold no [MASK]
    np.testing.assert_array_equal(corrupted[~loss], tok[~loss])
    assert loss[:, layout.target_slice].sum(1).min() >= 1


def test_block_masking_half_rate_is_18_contiguous():
    layout = LAYOUTS[Objective.PO]
    batch = 64
    tokens = clean_tokens(Objective.PO, batch)
    out = jitted(Objective.PO)(jax.random.key(1), tokens, rho=jnp.full((batch,), 0.5))
    check_target_only(tokens, out, layout)
    m = np.asarray(out.loss_mask)[:, layout.target_slice]
    starts = []
    for row in m:
        idx = np.flatnonzero(row)
        assert idx.size == 18  # round(0.5 * 35) = round(17.5) = 18
        assert np.array_equal(idx, np.arange(idx[0], idx[0] + 18))
        starts.append(idx[0])
    assert min(starts) >= 0 and max(starts) <= 35 - 18 and len(set(starts)) > 5


@pytest.mark.parametrize("rho,n", [(1e-3, 1), (0.01, 1), (0.1, 4), (0.3, 10), (0.99, 35), (1.0, 35)])
def test_block_length_rule(rho, n):
    m = np.asarray(block_mask(jax.random.key(0), jnp.full((8,), rho, jnp.float32), 35))
    assert (m.sum(1) == n).all()
    for row in m:
        idx = np.flatnonzero(row)
        assert idx[-1] - idx[0] + 1 == n


def test_block_start_uniform():
    m = np.asarray(block_mask(jax.random.key(3), jnp.full((4000,), 0.9, jnp.float32), 10))  # n = 9
    starts = m.argmax(1)
    assert set(starts.tolist()) == {0, 1}
    assert abs(starts.mean() - 0.5) < 0.05


def test_iid_statistics_vision_target():
    layout = LAYOUTS[Objective.WM]
    batch = 2000
    tokens = clean_tokens(Objective.WM, batch)
    out = jitted(Objective.WM)(jax.random.key(2), tokens, rho=jnp.full((batch,), 0.3))
    check_target_only(tokens, out, layout)
    m = np.asarray(out.loss_mask)[:, layout.target_slice].astype(float)
    assert abs(m.mean() - 0.3) < 0.01
    assert np.abs(m.mean(0) - 0.3).max() < 0.05  # every position equally likely
    # per-row counts ~ Binomial(16, 0.3): variance 3.36 (a block rule would give 0)
    assert abs(m.sum(1).var() - 16 * 0.3 * 0.7) < 0.5


def test_at_least_one_rule_on_four_token_target():
    key = jax.random.key(4)
    m = np.asarray(iid_mask(key, jnp.full((4000,), 1e-3, jnp.float32), 4))
    assert (m.sum(1) == 1).all()
    freq = m.mean(0)
    assert np.abs(freq - 0.25).max() < 0.03


def test_text_target_tu_and_gp():
    for objective in (Objective.TU, Objective.GP):
        layout = LAYOUTS[objective]
        tokens = clean_tokens(objective, 32)
        out = jitted(objective)(jax.random.key(5), tokens)
        check_target_only(tokens, out, layout)
        assert out.rho.shape == (32,)


def test_sampled_rho_and_determinism():
    rho = np.asarray(sample_rho(jax.random.key(0), 20000, eps=1e-3))
    assert rho.min() >= 1e-3 and rho.max() < 1.0 and abs(rho.mean() - 0.5) < 0.01
    tokens = clean_tokens(Objective.PO, 8)
    a = jitted(Objective.PO)(jax.random.key(7), tokens)
    b = jitted(Objective.PO)(jax.random.key(7), tokens)
    c = jitted(Objective.PO)(jax.random.key(8), tokens)
    np.testing.assert_array_equal(a.tokens, b.tokens)
    assert not np.array_equal(a.loss_mask, c.loss_mask) or not np.array_equal(a.rho, c.rho)
    # n_b follows the sampled rho
    n = np.asarray(a.loss_mask).sum(1)
    np.testing.assert_array_equal(n, np.clip(np.round(np.asarray(a.rho) * 35), 1, 35))


def test_shape_errors():
    with pytest.raises(ValueError, match="expects"):
        corrupt(jax.random.key(0), jnp.zeros((2, 5), jnp.int32), LAYOUTS[Objective.PO], MASK)
    with pytest.raises(ValueError, match="rho shape"):
        corrupt(jax.random.key(0), clean_tokens(Objective.PO, 2), LAYOUTS[Objective.PO], MASK,
                rho=jnp.ones((3,)))
