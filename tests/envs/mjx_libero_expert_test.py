"""Every task: goal false in all 50 stored initial states, true at the scripted expert's final state."""

import jax
import numpy as np
import pytest

from dynin_jax.envs import mjx_libero
from dynin_jax.envs.mjx_libero import experts


# libero_10 has its own smoke/slow tests (mjx_libero_long_expert_test.py): its episodes are 2-4x longer.
@pytest.mark.parametrize("name", mjx_libero.list_tasks("libero_spatial") + mjx_libero.list_tasks("libero_object")
                         + mjx_libero.list_tasks("libero_goal"))
def test_goal_false_at_reset_true_after_expert(name):
    env = mjx_libero.make(name, num_envs=50, backend="c")
    state = env.reset(jax.random.split(jax.random.key(0), 50), init_ids=np.arange(50))
    assert not np.any(env.success(state)), "goal already holds in a stored initial state"
    one = mjx_libero.make(name, num_envs=1, backend="c")
    state = one.reset(jax.random.key(0), init_ids=[7])
    final, _ = experts.rollout(one, state)
    assert bool(final.success[0]) and bool(np.asarray(one.success(final))[0])
    assert final.t[0] < one.max_steps
