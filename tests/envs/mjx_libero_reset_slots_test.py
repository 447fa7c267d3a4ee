"""Env.reset_slots: the masked envs restart exactly as a fresh reset (state, readout, renders, perturbation draws,
instructions), the others keep their state, and stepping the merged batch continues both as if unmerged."""

import jax
import numpy as np
import pytest

from dynin_jax.envs import mjx_libero  # sets MUJOCO_GL before mujoco is imported
from dynin_jax.envs.mjx_libero import render

TASK = "libero_spatial/0"
MASK = np.array([False, True, False])


def _rows(tree, rows):
    return [np.asarray(x)[rows] for x in jax.tree.leaves(tree)]


def _same_rows(a, b, rows):
    for x, y in zip(_rows(a, rows), _rows(b, rows), strict=True):
        np.testing.assert_array_equal(x, y)


def _actions(seed):
    a = np.random.default_rng(seed).uniform(-1, 1, (3, 7)).astype(np.float32)
    a[:, 6] = [1.0, -1.0, 1.0]
    return a


@pytest.mark.parametrize("perturb", [None, "camera=1,language=1"])
def test_reset_slots_c_backend(perturb):
    cams = ("agentview",) if render.gl_available() else ()
    env = mjx_libero.make(TASK, num_envs=3, cameras=cams, image_size=32, perturb=perturb)
    old = env.reset(jax.random.split(jax.random.key(0), 3), init_ids=[0, 1, 2])
    for i in range(3):
        old, *_ = env.step(old, _actions(i), render=False)
    keys, ids = jax.random.split(jax.random.key(1), 3), np.array([5, 6, 7])
    merged = env.reset_slots(old, keys, ids, MASK)
    fresh = env.reset(keys, init_ids=ids)
    _same_rows(merged, fresh, MASK)
    _same_rows(merged, old, ~MASK)
    assert np.asarray(merged.init_id).tolist() == [0, 6, 2] and np.asarray(merged.t).tolist() == [3, 0, 3]
    assert env.instructions(merged) == [env.instructions(old)[0], env.instructions(fresh)[1], env.instructions(old)[2]]
    if cams:
        img = env.render(merged)["agentview_image"]
        np.testing.assert_array_equal(img[MASK], env.render(fresh)["agentview_image"][MASK])
        np.testing.assert_array_equal(img[~MASK], env.render(old)["agentview_image"][~MASK])
    for i in range(2):       # the merged batch steps each row as its own batch would
        a = _actions(10 + i)
        merged, *_ = env.step(merged, a, render=False)
        old, *_ = env.step(old, a, render=False)
        fresh, *_ = env.step(fresh, a, render=False)
    _same_rows(merged, fresh, MASK)
    _same_rows(merged, old, ~MASK)
    assert env.reset_slots(old, keys, ids, np.zeros(3, bool)) is old
    with pytest.raises(ValueError, match="mask must be bool"):
        env.reset_slots(old, keys, ids, [True])


@pytest.mark.slow
def test_reset_slots_mjx_backend():
    env = mjx_libero.make(TASK, num_envs=3, backend="mjx")
    old = env.reset(jax.random.split(jax.random.key(0), 3), init_ids=[0, 1, 2])
    keys, ids = jax.random.split(jax.random.key(1), 3), np.array([5, 6, 7])
    merged = env.reset_slots(old, keys, ids, MASK)
    fresh = env.reset(keys, init_ids=ids)
    _same_rows(merged, fresh, MASK)
    _same_rows(merged, old, ~MASK)
    assert isinstance(merged.physics.qpos, jax.Array)
