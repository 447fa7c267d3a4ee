"""Candidate construction, energies and the two-part acceptance gate (paper eqs. rerank_score,
rerank_gate) against numpy re-implementations."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dynin_jax.inference import Backbone, build_query, single_layout
from dynin_jax.inference.layouts import instruction_span
from dynin_jax.inference.rerank import (RerankSettings, candidate_actions, policy_prior_energy, rerank_gate,
                                        select, wm_energy)
from dynin_jax.tokens import Modality

from inference_fakes import LAYOUT_CFG, SPACE, slicing_head

RNG = np.random.default_rng(0)


def np_candidates(c0, conf, probs, m, k, combined):
    out = []
    for b in range(c0.shape[0]):
        pos = sorted(range(c0.shape[1]), key=lambda i: (conf[b, i], i))[:m]
        alts = []
        for i in pos:
            order = sorted((v for v in range(probs.shape[-1]) if v != c0[b, i]), key=lambda v: (-probs[b, i, v], v))
            alts.append(order[:k])
        rows = []
        for j, i in enumerate(pos):
            for r in range(k):
                c = c0[b].copy()
                c[i] = alts[j][r]
                rows.append(c)
        if combined:
            for r in range(k):
                c = c0[b].copy()
                for j, i in enumerate(pos):
                    c[i] = alts[j][r]
                rows.append(c)
        out.append(np.stack(rows))
    return np.stack(out)


@pytest.mark.parametrize("combined", [True, False])
def test_candidates_match_numpy(combined):
    b, t, v = 3, 35, 32
    probs = RNG.dirichlet(np.ones(v) * 0.5, (b, t)).astype(np.float32)
    c0 = probs.argmax(-1)
    conf = probs.max(-1)
    s = RerankSettings(num_positions=4, top_k=3, combined=combined)
    got = np.asarray(candidate_actions(jnp.asarray(c0), jnp.asarray(conf), jnp.asarray(probs), s))
    assert got.shape == (b, s.num_candidates(), t)
    np.testing.assert_array_equal(got, np_candidates(c0, conf, probs, 4, 3, combined))


def test_policy_prior_energy():
    probs = RNG.dirichlet(np.ones(8), (2, 5)).astype(np.float32)
    cands = RNG.integers(0, 8, (2, 4, 5))
    want = -np.mean(np.log(np.take_along_axis(probs[:, None], cands[..., None], -1)[..., 0]), -1)
    np.testing.assert_allclose(policy_prior_energy(jnp.asarray(cands), jnp.asarray(probs)), want, rtol=1e-5)


def np_select(c0, cands, e_wm, e_po, alpha, delta):
    j = e_wm + alpha * e_po
    acts, acc = [], []
    for r in range(j.shape[0]):
        k = int(np.argmin(j[r, 1:]))
        ok = (e_wm[r, 0] - e_wm[r, 1 + k] >= delta) and (j[r, 0] - j[r, 1 + k] > 0)
        acc.append(ok)
        acts.append(cands[r, k] if ok else c0[r])
    return np.stack(acts), np.asarray(acc)


def test_gate_cases():
    # row 0: c* improves both -> accepted; row 1: WM margin below delta -> kept;
    # row 2: WM improves by delta but the prior makes J worse -> kept; row 3: exact margin -> accepted
    c0 = np.zeros((4, 3), np.int32)
    cands = np.stack([np.full((2, 3), r + 1) for r in range(4)]).astype(np.int32)
    e_wm = np.array([[2.0, 1.0, 1.5], [2.0, 1.95, 1.99], [2.0, 1.5, 1.6], [2.0, 1.75, 1.9]], np.float32)
    e_po = np.array([[0.1, 0.2, 0.2], [0.1, 0.1, 0.1], [0.1, 2.0, 2.0], [0.1, 0.1, 0.1]], np.float32)
    s = RerankSettings(alpha_prior=0.5, delta=0.25)
    r = select(jnp.asarray(c0), jnp.asarray(cands), jnp.asarray(e_wm), jnp.asarray(e_po), s)
    want_a, want_acc = np_select(c0, cands, e_wm, e_po, 0.5, 0.25)
    np.testing.assert_array_equal(np.asarray(r.accepted), [True, False, False, True])
    np.testing.assert_array_equal(np.asarray(r.accepted), want_acc)
    np.testing.assert_array_equal(np.asarray(r.actions), want_a)
    assert bool(rerank_gate(2.0, 1.0, 2.0, 1.0, 0.0)) is False  # no strict J improvement


def test_gate_random_against_numpy():
    e_wm = RNG.uniform(0, 3, (64, 6)).astype(np.float32)
    e_po = RNG.uniform(0, 3, (64, 6)).astype(np.float32)
    c0 = RNG.integers(0, 32, (64, 7)).astype(np.int32)
    cands = RNG.integers(0, 32, (64, 5, 7)).astype(np.int32)
    for alpha, delta in [(0.0, 0.0), (0.7, 0.3), (2.0, -0.1)]:
        r = select(jnp.asarray(c0), jnp.asarray(cands), jnp.asarray(e_wm), jnp.asarray(e_po),
                   RerankSettings(alpha_prior=alpha, delta=delta))
        want_a, want_acc = np_select(c0, cands, e_wm, e_po, alpha, delta)
        np.testing.assert_array_equal(np.asarray(r.accepted), want_acc)
        np.testing.assert_array_equal(np.asarray(r.actions), want_a)


def test_wm_energy_scores_every_candidate_against_one_reference():
    wm = single_layout("wm", LAYOUT_CFG)
    a, y_span = wm.span("action"), wm.span("next_image")
    seen = []
    table = jnp.asarray(RNG.normal(size=(SPACE.action_size, SPACE.total)), jnp.float32)

    def forward(params, tokens):  # logits at every position depend on the first action token
        jax.debug.callback(lambda t: seen.append(np.asarray(t)), tokens)
        return jnp.broadcast_to(table[tokens[:, a.start] - SPACE.action_start][:, None],
                                tokens.shape + (SPACE.total,))
    parts = {"image": RNG.integers(*SPACE.range(Modality.VISION), (2, 16)),
             "instruction": instruction_span([[80, 81]] * 2, LAYOUT_CFG.instruction_len, SPACE),
             "action": RNG.integers(SPACE.action_start, SPACE.action_start + 32, (2, 35))}
    tokens = build_query(wm, parts, SPACE, 2)
    cands = RNG.integers(SPACE.action_start, SPACE.action_start + 32, (2, 3, 35)).astype(np.int32)
    y = RNG.integers(*SPACE.range(Modality.VISION), (2, 16))
    vocab = SPACE.range(Modality.VISION)
    e = np.asarray(wm_energy(Backbone(forward=forward, head=slicing_head), None, wm, jnp.asarray(tokens),
                             jnp.asarray(cands), jnp.asarray(y), vocab))
    rows = seen[0].reshape(2, 3, -1)
    np.testing.assert_array_equal(rows[..., a.slice], cands)              # each candidate in its row
    assert (rows[..., y_span.slice] == SPACE.mask_id).all()               # next state masked
    np.testing.assert_array_equal(rows[..., :a.start], np.broadcast_to(tokens[:, None, :a.start], (2, 3, a.start)))
    lg = np.asarray(table)[cands[..., 0] - SPACE.action_start][..., vocab[0]:vocab[1]].astype(np.float64)
    logp = lg - np.log(np.exp(lg - lg.max(-1, keepdims=True)).sum(-1, keepdims=True)) - lg.max(-1, keepdims=True)
    want = -np.take_along_axis(logp, (y - vocab[0])[:, None, :].repeat(3, 1), -1).mean(-1)
    np.testing.assert_allclose(e, want, rtol=1e-5)
