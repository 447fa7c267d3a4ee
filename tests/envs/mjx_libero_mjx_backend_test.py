"""MJX-JAX backend == C backend (same task API), and a batch equals single-env runs under jit(vmap).

Slow on CPU (each batch size compiles the jitted control step, ~2-3 min; the persistent cache helps).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dynin_jax.envs import mjx_libero

pytestmark = pytest.mark.slow
TASK = "libero_spatial/0"
IDS = [0, 3]


def _actions():
    rng = np.random.default_rng(1)
    a = rng.uniform(-1, 1, (3, 2, 7)).astype(np.float32)
    a[:, :, 6] = [1.0, -1.0]
    return a


@pytest.fixture(scope="module")
def runs():
    keys = jax.random.split(jax.random.key(0), 2)
    out = {}
    for backend in ("c", "mjx"):
        env = mjx_libero.make(TASK, num_envs=2, backend=backend)
        s = env.reset(keys, init_ids=IDS)
        for a in _actions():
            s, obs, r, done, info = env.step(s, jnp.asarray(a) if backend == "mjx" else a)
        out[backend] = (env, jax.device_get(s), jax.device_get(obs))
    return out


def test_mjx_matches_c_backend(runs):
    _, sc, oc = runs["c"]
    _, sm, om = runs["mjx"]
    np.testing.assert_allclose(np.asarray(sm.ro.qpos), sc.ro.qpos, atol=2e-3)
    np.testing.assert_allclose(np.asarray(om["state"]), oc["state"], atol=2e-3)
    np.testing.assert_array_equal(np.asarray(sm.t), sc.t)
    np.testing.assert_array_equal(np.asarray(sm.success), sc.success)


def test_mjx_batch_equals_single_runs(runs):
    env2, s2, _ = runs["mjx"]
    env1 = mjx_libero.make(TASK, num_envs=1, backend="mjx")
    s1 = env1.reset(jax.random.split(jax.random.key(0), 1), init_ids=[IDS[1]])
    for a in _actions():
        s1, *_ = env1.step(s1, jnp.asarray(a[1:2]))
    np.testing.assert_allclose(np.asarray(s1.ro.qpos[0]), np.asarray(s2.ro.qpos[1]), atol=1e-4)


def _warp():
    from dynin_jax.envs.mjx_libero.physics.mjx_backend import warp_available
    return warp_available()


@pytest.mark.parametrize("impl", ["jax", pytest.param("warp", marks=pytest.mark.skipif(
    not _warp(), reason="impl='warp' needs warp-lang"))])
def test_expert_solves_a_task_under_mjx(impl):
    """The shared (numpy-or-jax) expert drives the MJX env to LIBERO success, goal contact read from MJX."""
    from dynin_jax.envs.mjx_libero import experts
    env = mjx_libero.make(TASK, num_envs=1, backend="mjx", impl=impl)
    state = env.reset(jax.random.split(jax.random.key(0), 1), init_ids=[IDS[1]])
    final, _ = experts.rollout(env, state)
    assert bool(np.asarray(final.success)[0]) and int(np.asarray(final.t)[0]) < env.max_steps


@pytest.mark.skipif(not _warp(), reason="impl='warp' needs warp-lang (pip install 'mujoco-mjx[warp]')")
def test_warp_impl_tracks_c_backend(runs):
    """impl='warp' (no step1/step2 split: torques lag one substep) stays within a few mm of the C backend."""
    _, sc, oc = runs["c"]
    env = mjx_libero.make(TASK, num_envs=2, backend="mjx", impl="warp")
    s = env.reset(jax.random.split(jax.random.key(0), 2), init_ids=IDS)
    for a in _actions():
        s, obs, *_ = env.step(s, jnp.asarray(a))
    np.testing.assert_allclose(np.asarray(obs["robot0_eef_pos"]), oc["robot0_eef_pos"], atol=5e-3)
    np.testing.assert_array_equal(np.asarray(s.success), sc.success)
