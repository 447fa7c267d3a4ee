"""Plackett-Luce likelihood of the controller (eq. online_rl_policy) against a numpy enumeration of
every (count, ordered subset) outcome, the sampler against those probabilities, the count range and
the commit rule."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dynin_jax.inference import controller as ctl

RNG = np.random.default_rng(0)
T = 5
# jitted once each: op-by-op dispatch would compile every primitive separately
HEADS = jax.jit(ctl.heads)
LOG_PROB = jax.jit(ctl.log_prob)
EVALUATE = jax.jit(ctl.evaluate)
SAMPLE = jax.jit(ctl.sample, static_argnames="greedy")
COMMIT = jax.jit(ctl.commit_mask)
INIT = jax.jit(ctl.init_params, static_argnums=0)


def np_outcome_log_prob(z, count_logits, masked, c, drawn):
    """log pi_cnt(c) + log PL(drawn) with plain numpy over the valid entries only."""
    m = list(np.flatnonzero(masked))
    lc = np.asarray(count_logits[:max(len(m), 1)], np.float64)
    lp = lc[c] - np.log(np.exp(lc - lc.max()).sum()) - lc.max()
    remaining = list(m)
    for i in drawn:
        zs = np.asarray([z[j] for j in remaining], np.float64)
        lp += z[i] - (np.log(np.exp(zs - zs.max()).sum()) + zs.max())
        remaining.remove(i)
    return lp


def outcomes(masked):
    m = list(np.flatnonzero(masked))
    for c in range(len(m)):
        for drawn in itertools.permutations(m, c):
            rest = [i for i in m if i not in drawn] + [i for i in range(masked.size) if not masked[i]]
            yield c, drawn, list(drawn) + rest


def random_heads(masked, seed):
    cfg = ctl.ControllerConfig(hidden_dim=6, action_len=T, width=8)
    params = INIT(cfg, jax.random.key(seed))
    params["count"]["w2"] = params["count"]["w2"] * 100.0   # a far-from-uniform count head
    params["pos"]["w2"] = params["pos"]["w2"] * 10.0
    feats = jnp.asarray(RNG.normal(size=(1, T, cfg.feature_dim)), jnp.float32)
    scores, count_logits, value = HEADS(params, feats, jnp.asarray(masked)[None])
    return params, feats, np.asarray(scores[0]), np.asarray(count_logits[0]), value


@pytest.mark.parametrize("masked", [[1, 1, 1, 1, 0], [1, 0, 1, 1, 1], [0, 0, 1, 0, 0], [1, 1, 1, 1, 1]])
def test_log_prob_matches_enumeration_and_sums_to_one(masked):
    masked = np.asarray(masked, bool)
    params, feats, z, cl, _ = random_heads(masked, seed=int(masked.sum()))
    outs = list(outcomes(masked))
    counts = jnp.asarray([c for c, _, _ in outs], jnp.int32)
    orders = jnp.asarray([o for _, _, o in outs], jnp.int32)
    n = len(outs)
    got = np.asarray(LOG_PROB(jnp.tile(jnp.asarray(z)[None], (n, 1)), jnp.tile(jnp.asarray(cl)[None], (n, 1)),
                                  counts, orders))
    want = np.asarray([np_outcome_log_prob(z, cl, masked, c, d) for c, d, _ in outs])
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.exp(want).sum(), 1.0, rtol=1e-6)
    np.testing.assert_allclose(np.exp(got).sum(), 1.0, rtol=1e-5)
    # `evaluate` re-scores recorded decisions through the same heads
    lp, ent, _ = EVALUATE(params, jnp.tile(feats, (n, 1, 1)), jnp.tile(jnp.asarray(masked)[None], (n, 1)),
                              counts, orders)
    np.testing.assert_allclose(np.asarray(lp), want, rtol=1e-4, atol=1e-5)
    assert np.all(np.isfinite(np.asarray(ent))) and np.all(np.asarray(ent) >= 0)


def test_sampler_frequencies_match_the_likelihood():
    masked = np.asarray([1, 0, 1, 1, 0], bool)
    _, _, z, cl, _ = random_heads(masked, seed=7)
    n = 6000
    keys = jax.random.split(jax.random.key(3), n)
    zj, clj, mj = jnp.asarray(z)[None], jnp.asarray(cl)[None], jnp.asarray(masked)[None]
    count, order = jax.jit(jax.vmap(lambda k: ctl.sample(zj, clj, mj, k, greedy=False)))(keys)
    count, order = np.asarray(count)[:, 0], np.asarray(order)[:, 0]
    seen = {}
    for c, o in zip(count, order):
        seen[(int(c), tuple(int(i) for i in o[:c]))] = seen.get((int(c), tuple(int(i) for i in o[:c])), 0) + 1
    for c, drawn, _ in outcomes(masked):
        p = np.exp(np_outcome_log_prob(z, cl, masked, c, drawn))
        f = seen.pop((c, tuple(drawn)), 0) / n
        assert abs(f - p) <= 4.5 * np.sqrt(p * (1 - p) / n) + 1e-3, (c, drawn, f, p)
    assert not seen   # nothing outside the support


def test_count_range_and_commit_rule():
    cfg = ctl.ControllerConfig(hidden_dim=4, action_len=7, width=8)
    params = INIT(cfg, jax.random.key(1))
    b = 64
    masked = RNG.uniform(size=(b, 7)) < RNG.uniform(0, 1, (b, 1))
    masked[0] = False
    masked[1] = [0, 0, 0, 1, 0, 0, 0]
    masked[2] = True
    feats = jnp.asarray(RNG.normal(size=(b, 7, cfg.feature_dim)), jnp.float32)
    scores, cl, value = HEADS(params, feats, jnp.asarray(masked))
    n_m = masked.sum(1)
    probs = np.asarray(jax.nn.softmax(cl, axis=-1))
    for i in range(b):
        assert probs[i, max(n_m[i], 1):].sum() == 0.0       # c in {0 .. |M| - 1}
    assert value.shape == (b,)
    for greedy in (True, False):
        for seed in range(5):
            count, order = SAMPLE(scores, cl, jnp.asarray(masked), jax.random.key(seed), greedy=greedy)
            count = np.asarray(count)
            assert np.all(count >= 0) and np.all(count <= np.maximum(n_m - 1, 0))
            commit = np.asarray(COMMIT(jnp.asarray(count), order, jnp.asarray(masked)))
            assert not (commit & ~masked).any()
            np.testing.assert_array_equal(commit.sum(1), n_m - np.where(n_m > 0, count, 0))
            assert np.all(commit.sum(1)[n_m > 0] >= 1)         # progress every step
            o = np.asarray(order)
            for i in range(b):                                # masked positions are drawn first
                assert set(o[i, :n_m[i]]) == set(np.flatnonzero(masked[i]))


def test_greedy_takes_likeliest_count_and_top_scores():
    masked = jnp.asarray([[1, 1, 1, 1, 0, 1]], bool)
    scores = jnp.asarray([[0.1, 2.0, -1.0, 1.5, 9.0, 0.3]])
    scores = jnp.where(masked, scores, ctl.NEG)
    cl = jnp.asarray([[0.0, 0.5, 3.0, 0.1, ctl.NEG, ctl.NEG]])
    count, order = SAMPLE(scores, cl, masked, None, greedy=True)
    assert int(count[0]) == 2
    commit = np.asarray(COMMIT(count, order, masked))[0]
    np.testing.assert_array_equal(commit, [1, 0, 1, 0, 0, 1])   # positions 1 and 3 (largest scores) remasked


def test_features_layout():
    probs = jnp.asarray([[[0.7, 0.2, 0.1], [1 / 3, 1 / 3, 1 / 3]]])
    hidden = jnp.ones((1, 2, 3))
    f = np.asarray(jax.jit(ctl.features, static_argnums=3)(hidden, probs, jnp.int32(7), 35))
    np.testing.assert_allclose(f[0, 0, 3:], [0.7, -(0.7 * np.log(0.7) + 0.2 * np.log(0.2) + 0.1 * np.log(0.1)),
                                             0.5, 28 / 35], rtol=1e-5)
    np.testing.assert_allclose(f[0, 1, 3:], [1 / 3, np.log(3), 0.0, 28 / 35], rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="trace_dtype"):
        ctl.ControllerConfig(hidden_dim=4, action_len=7, trace_dtype="int8")
