"""GAE against a numpy loop and a hand-computed case; PPO on a toy bandit raises the expected return;
KL / clip-fraction diagnostics; advantages over each env's decision sequence."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dynin_jax.inference import controller as ctl
from dynin_jax.rl import ppo
from dynin_jax.rl.rollout import Transitions
from dynin_jax.rl.train import advantages

RNG = np.random.default_rng(0)
GAE = jax.jit(ppo.gae, static_argnames="lam")


def np_gae(r, v, d, done, lam):
    e, s = r.shape
    adv = np.zeros((e, s))
    for i in range(e):
        acc = 0.0
        for t in reversed(range(s)):
            nxt = v[i, t + 1] if t + 1 < s else 0.0
            cont = 0.0 if done[i, t] else d[i, t]
            delta = r[i, t] + cont * nxt - v[i, t]
            acc = delta + cont * lam * acc
            adv[i, t] = acc
    return adv, adv + v


def test_gae_matches_numpy_loop():
    e, s = 4, 9
    r, v = RNG.normal(size=(e, s)), RNG.normal(size=(e, s))
    d = np.where(RNG.uniform(size=(e, s)) < 0.4, 0.9, 1.0)
    done = RNG.uniform(size=(e, s)) < 0.2
    done[:, -1] = True
    adv, ret = GAE(r, v, d, done, lam=0.8)
    want_adv, want_ret = np_gae(r, v, d, done, 0.8)
    np.testing.assert_allclose(np.asarray(adv), want_adv, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(ret), want_ret, rtol=1e-5, atol=1e-5)


def test_gae_hand_computed():
    # one episode of 3 decisions; gamma 0.5 after the second (a chunk boundary), 1 inside the chunk
    r = np.array([[-0.1, -0.1, 1.0]])
    v = np.array([[0.2, 0.4, 0.6]])
    d = np.array([[1.0, 0.5, 0.5]])
    done = np.array([[False, False, True]])
    lam = 0.5
    d2 = 1.0 - 0.6                          # delta_2 = r2 - v2 (terminal)
    d1 = -0.1 + 0.5 * 0.6 - 0.4
    d0 = -0.1 + 1.0 * 0.4 - 0.2
    a2, a1 = d2, d1 + 0.5 * lam * d2
    a0 = d0 + 1.0 * lam * a1
    adv, ret = GAE(r, v, d, done, lam=lam)
    np.testing.assert_allclose(np.asarray(adv)[0], [a0, a1, a2], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(ret)[0], [a0 + 0.2, a1 + 0.4, a2 + 0.6], rtol=1e-6)


def test_advantages_follow_each_env_sequence():
    # env 0: 3 decisions, env 1: 2 decisions (flat rows env-major); padding must not leak across envs
    n = 5
    tr = Transitions(features=np.zeros((n, 2, 3), np.float32), masked=np.ones((n, 2), bool),
                     count=np.zeros(n, np.int32), order=np.zeros((n, 2), np.int32),
                     reward=np.array([0.0, -1.0, 2.0, 1.0, 3.0], np.float32),
                     discount=np.array([1.0, 0.9, 0.9, 0.9, 0.9], np.float32),
                     done=np.array([False, False, True, False, True]), env=np.array([0, 0, 0, 1, 1], np.int32),
                     chunk_end=np.array([False, True, True, True, True]))
    values = RNG.normal(size=n).astype(np.float32)
    adv, ret = advantages(tr, values, 2, 0.7)
    a0, _ = np_gae(tr.reward[None, :3], values[None, :3], tr.discount[None, :3], tr.done[None, :3], 0.7)
    a1, _ = np_gae(tr.reward[None, 3:], values[None, 3:], tr.discount[None, 3:], tr.done[None, 3:], 0.7)
    np.testing.assert_allclose(adv, np.concatenate([a0[0], a1[0]]), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(ret, adv + values, rtol=1e-5, atol=1e-6)


def expected_bandit_return(params, feats, masked):
    """E[r] for r = 1[c == 1 and the remasked position is 0], exactly (count prob x first-draw prob)."""
    scores, cl, _ = jax.jit(ctl.heads)(params, feats, masked)
    p_c1 = jax.nn.softmax(cl, axis=-1)[:, 1]
    p_first0 = jax.nn.softmax(scores, axis=-1)[:, 0]
    return float(jnp.mean(p_c1 * p_first0))


SEED = 0


def test_ppo_improves_a_toy_bandit():
    cfg = ctl.ControllerConfig(hidden_dim=3, action_len=4, width=16)
    params = ctl.init_params(cfg, jax.random.key(0))
    n = 256
    feats = jnp.asarray(np.random.default_rng(SEED).normal(size=(n, 4, cfg.feature_dim)), jnp.float32)
    masked = jnp.ones((n, 4), bool)
    pcfg = ppo.PPOConfig(lr=1e-2, epochs=4, minibatch_size=64, entropy_coef=0.0, max_grad_norm=1.0)
    tx = ppo.make_optimizer(pcfg)
    opt_state = tx.init(params)
    step = ppo.make_update_step(pcfg, tx)
    sample = jax.jit(lambda p, k: ctl.sample(*ctl.heads(p, feats, masked)[:2], masked, k, greedy=False))
    before = expected_bandit_return(params, feats, masked)
    kls, clips = [], []
    for it in range(6):
        count, order = sample(params, jax.random.key(10 + it))
        reward = ((np.asarray(count) == 1) & (np.asarray(order)[:, 0] == 0)).astype(np.float32)
        data = {"features": np.asarray(feats), "masked": np.asarray(masked), "count": np.asarray(count),
                "order": np.asarray(order)}
        old_logp, values = ppo.evaluate_decisions(params, data, chunk=64)
        adv, ret = GAE(reward[:, None], values[:, None], np.ones((n, 1)), np.ones((n, 1), bool), lam=0.95)
        np.testing.assert_allclose(np.asarray(adv)[:, 0], reward - values, rtol=1e-5, atol=1e-6)  # one-step episodes
        data.update(old_log_prob=old_logp, old_value=values, advantages=np.asarray(adv)[:, 0],
                    returns=np.asarray(ret)[:, 0])
        params, opt_state, m = ppo.ppo_update(params, opt_state, data, jax.random.key(it), cfg=pcfg, update_step=step)
        kls.append(m["approx_kl"])
        clips.append(m["clip_frac"])
    after = expected_bandit_return(params, feats, masked)
    assert after > 2.5 * before, (before, after)
    assert all(k >= 0 for k in kls) and all(0 <= c <= 1 for c in clips) and max(clips) > 0


def test_ppo_loss_clips_and_masks_padding():
    cfg = ctl.ControllerConfig(hidden_dim=2, action_len=3, width=4)
    params = ctl.init_params(cfg, jax.random.key(0))
    feats = jnp.asarray(RNG.normal(size=(4, 3, cfg.feature_dim)), jnp.float32)
    masked = jnp.ones((4, 3), bool)
    count = jnp.asarray([0, 1, 2, 1], jnp.int32)
    order = jnp.tile(jnp.arange(3, dtype=jnp.int32), (4, 1))
    logp, _, value = jax.jit(ctl.evaluate)(params, feats, masked, count, order)
    batch = {"features": feats, "masked": masked, "count": count, "order": order,
             "old_log_prob": logp - jnp.asarray([0.0, 1.0, -1.0, 5.0]),   # ratios 1, e, 1/e, e^5
             "advantages": jnp.asarray([1.0, 1.0, -1.0, 100.0]), "returns": value, "old_value": value,
             "weight": jnp.asarray([1.0, 1.0, 1.0, 0.0])}                  # the last row is padding
    pcfg = ppo.PPOConfig(clip_eps=0.2)
    loss, m = jax.jit(ppo.ppo_loss, static_argnames="cfg")(params, batch, cfg=pcfg)
    # surrogates: min(1*1, 1*1) = 1; min(e, 1.2) = 1.2; -1 * max(1/e, 0.8) = -0.8
    np.testing.assert_allclose(float(m["pg_loss"]), -(1.0 + 1.2 - 0.8) / 3, rtol=1e-5)
    np.testing.assert_allclose(float(m["clip_frac"]), 2 / 3, rtol=1e-6)
    k3 = [(np.exp(x) - 1 - x) for x in (0.0, 1.0, -1.0)]
    np.testing.assert_allclose(float(m["approx_kl"]), np.mean(k3), rtol=1e-5)
    np.testing.assert_allclose(float(m["value_loss"]), 0.0, atol=1e-7)


def test_config_errors():
    with pytest.raises(ValueError, match="clip_eps"):
        ppo.PPOConfig(clip_eps=1.5)
    with pytest.raises(ValueError, match="no transitions"):
        ppo.ppo_update({}, None, {"count": np.zeros((0,), np.int32)}, jax.random.key(0), cfg=ppo.PPOConfig(),
                       update_step=None)
