"""MDM loss, expected-bin MAE and the mixture against numpy loops and hand-computed numbers."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dynin_jax.objectives import (
    LayoutConfig,
    Objective,
    corrupt,
    expected_bin_mae,
    make_layouts,
    mdm_loss,
    mixture_loss,
    select_target,
    target_vocab_range,
)
from dynin_jax.tokens import Modality, TokenSpace

SPACE = TokenSpace.tiny()


def np_mdm(logits, labels, mask, rho):
    B, T, V = logits.shape
    per_row = []
    for b in range(B):
        total = 0.0
        for i in range(T):
            if mask[b, i]:
                z = logits[b, i].astype(np.float64)
                lse = z.max() + math.log(sum(math.exp(v - z.max()) for v in z))
                total += lse - z[labels[b, i]]
        if mask[b].any():
            per_row.append(total / (rho[b] * T))
    return sum(per_row) / max(len(per_row), 1)


def np_bin_mae(logits, target, mask):
    B, T, R = logits.shape
    rows = []
    for b in range(B):
        errs = []
        for i in range(T):
            if mask[b, i]:
                z = logits[b, i].astype(np.float64)
                p = np.exp(z - z.max())
                p /= p.sum()
                centers = [2 * (r + 0.5) / R - 1 for r in range(R)]
                errs.append(abs(sum(p[r] * centers[r] for r in range(R)) - target[b, i]))
        if errs:
            rows.append(sum(errs) / len(errs))
    return sum(rows) / max(len(rows), 1)


def random_case(seed, B=5, T=7, V=11):
    rng = np.random.default_rng(seed)
    logits = rng.normal(0, 3, (B, T, V)).astype(np.float32)
    labels = rng.integers(0, V, (B, T)).astype(np.int32)
    mask = rng.random((B, T)) < 0.4
    mask[np.arange(B), rng.integers(0, T, B)] = True
    rho = rng.uniform(1e-3, 1, B).astype(np.float32)
    return logits, labels, mask, rho


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_mdm_loss_matches_numpy(seed):
    logits, labels, mask, rho = random_case(seed)
    got = float(jax.jit(mdm_loss)(logits, labels, mask, rho))
    np.testing.assert_allclose(got, np_mdm(logits, labels, mask, rho), rtol=1e-5)


def test_mdm_loss_hand_case():
    # uniform logits over 4 classes: -log p = log 4; T = 4, 2 masked, rho = 0.5 -> 2 log4 / (0.5 * 4)
    logits = np.zeros((1, 4, 4), np.float32)
    mask = np.array([[True, False, True, False]])
    got = float(mdm_loss(logits, np.zeros((1, 4), np.int32), mask, np.array([0.5], np.float32)))
    np.testing.assert_allclose(got, math.log(4), rtol=1e-6)
    # a second row with rho = 0.25 and one masked: log4 / (0.25 * 4) = log4; mean of both = log 4
    logits2 = np.zeros((2, 4, 4), np.float32)
    mask2 = np.array([[True, False, True, False], [False, False, False, True]])
    got2 = float(mdm_loss(logits2, np.zeros((2, 4), np.int32), mask2, np.array([0.5, 0.25], np.float32)))
    np.testing.assert_allclose(got2, math.log(4), rtol=1e-6)


def test_rows_without_mask_are_excluded():
    logits, labels, mask, rho = random_case(3, B=4)
    padded_mask = mask.copy()
    padded_mask[2] = False
    got = float(mdm_loss(logits, labels, padded_mask, rho))
    keep = [0, 1, 3]
    want = float(mdm_loss(logits[keep], labels[keep], mask[keep], rho[keep]))
    np.testing.assert_allclose(got, want, rtol=1e-6)
    assert float(mdm_loss(logits, labels, np.zeros_like(mask), rho)) == 0.0


def test_mdm_loss_gradient_only_on_masked_positions():
    logits, labels, mask, rho = random_case(4)
    g = np.asarray(jax.grad(mdm_loss)(jnp.asarray(logits), labels, mask, rho))
    assert np.isfinite(g).all()
    assert np.abs(g[~mask]).max() == 0 and np.abs(g[mask]).max() > 0


@pytest.mark.parametrize("seed,R", [(0, 8), (1, 32), (2, 5)])
def test_expected_bin_mae_matches_numpy(seed, R):
    rng = np.random.default_rng(seed)
    logits = rng.normal(0, 2, (4, 6, R)).astype(np.float32)
    target = rng.uniform(-1, 1, (4, 6)).astype(np.float32)
    mask = rng.random((4, 6)) < 0.5
    mask[:, 0] = True
    if seed == 0:
        mask[3] = False  # a row without masked positions is left out of the mean
    got = float(jax.jit(expected_bin_mae)(logits, target, mask))
    np.testing.assert_allclose(got, np_bin_mae(logits, target, mask), rtol=1e-5, atol=1e-7)


def test_expected_bin_mae_hand_case():
    # B_A = 2: centres -0.5, +0.5; all mass on bin 1 -> prediction 0.5
    logits = np.array([[[-1e4, 0.0], [0.0, 0.0]]], np.float32)  # position 1: prediction 0
    target = np.array([[1.0, -0.25]], np.float32)
    got = float(expected_bin_mae(logits, target, np.array([[True, True]])))
    np.testing.assert_allclose(got, (0.5 + 0.25) / 2, rtol=1e-6)


def test_mixture_loss_numbers():
    lam = {"po": 1.0, "wm": 0.2, "tu": 0.05, "gp": 0.2}
    reqs = [(Objective.PO, 2.0, 0.5), ("wm", 1.0, None), ("PO", 3.0, 1.0), (Objective.GP, 4.0, None)]
    # (1 (2 + 0.2 * 0.5) + 0.2 * 1 + 1 (3 + 0.2 * 1) + 0.2 * 4) / 4 = 6.3 / 4
    np.testing.assert_allclose(float(mixture_loss(reqs, lam, beta=0.2)), 1.575, rtol=1e-7)
    # Stage 2: PO without the auxiliary
    np.testing.assert_allclose(float(mixture_loss([("po", jnp.float32(2.0), None)], lam, 0.2)), 2.0)


def test_mixture_loss_errors():
    with pytest.raises(ValueError, match="empty"):
        mixture_loss([], {"po": 1.0}, 0.2)
    with pytest.raises(ValueError, match="no lambda for objective tu"):
        mixture_loss([("tu", 1.0, None)], {"po": 1.0}, 0.2)
    with pytest.raises(ValueError, match="PO only"):
        mixture_loss([("wm", 1.0, 0.3)], {"wm": 1.0}, 0.2)
    with pytest.raises(ValueError, match="unknown objective"):
        mixture_loss([("xx", 1.0, None)], {"po": 1.0}, 0.2)


def test_target_vocab_range_per_objective():
    cfg = LayoutConfig(image_tokens=4, instruction_len=6, action_len=7)
    L = make_layouts(cfg)
    assert target_vocab_range(L[Objective.PO], SPACE, 32) == (672, 704)
    assert target_vocab_range(L[Objective.WM], SPACE, 32) == (384, 640)
    assert target_vocab_range(L[Objective.GP], SPACE, 32) == (384, 640)
    assert target_vocab_range(L[Objective.TU], SPACE, 32) == (0, 384)
    with pytest.raises(ValueError, match="num_bins"):
        target_vocab_range(L[Objective.PO], SPACE, 65)


def test_end_to_end_select_target_and_loss():
    """corrupt -> select_target -> losses; labels are ids relative to the action slice."""
    cfg = LayoutConfig(image_tokens=4, instruction_len=6, action_len=7)
    layout = make_layouts(cfg)[Objective.PO]
    rng = np.random.default_rng(0)
    B, num_bins = 3, 16
    tokens = rng.integers(0, 250, (B, layout.length))
    tokens[:, layout.target_slice] = SPACE.action_start + rng.integers(0, num_bins, (B, 7))
    tokens = jnp.asarray(tokens, jnp.int32)
    out = corrupt(jax.random.key(0), tokens, layout, SPACE.mask_id)
    logits = jnp.asarray(rng.normal(size=(B, layout.length, SPACE.total)), jnp.float32)
    vr = target_vocab_range(layout, SPACE, num_bins)
    lg, labels, m = select_target(logits, tokens, out.loss_mask, layout, vr)
    assert lg.shape == (B, 7, num_bins) and labels.shape == m.shape == (B, 7)
    assert int(labels.min()) >= 0 and int(labels.max()) < num_bins
    assert layout.target.modality == Modality.ACTION
    want = np_mdm(np.asarray(lg), np.asarray(labels), np.asarray(m), np.asarray(out.rho))
    np.testing.assert_allclose(float(mdm_loss(lg, labels, m, out.rho)), want, rtol=1e-5)
