"""The action path a trained policy's chunks take to the env, checked end to end without a model.

An expert episode's LIBERO actions go the way of training data (standard interface, per-source q01/q99
statistics, uniform bins) and back the way of a checkpoint policy's output (bin centres, the eval
driver's conversion to env actions). Replayed open loop from the same stored initial state in the
deterministic C backend, the decoded actions must still solve the task; the same decoded actions
without the env conversion (the gripper sign of the training data) must not.
"""

import jax
import numpy as np
import pytest

from dynin_jax.envs import mjx_libero
from dynin_jax.envs.mjx_libero import experts
from dynin_jax.envs.mjx_libero.physics.controller import env_actions_from_standard, standard_from_env_actions
from dynin_jax.eval.policies import env_chunk
from dynin_jax.tokenizers.action import ActionStats, detokenize_with_stats, tokenize_with_stats
from dynin_jax.tokens import TokenSpace

TASK = "libero_spatial/0"
INIT = 3


class _CheckpointLike:
    action_convention = "standard"


@pytest.fixture(scope="module")
def expert_episode():
    env = mjx_libero.make(TASK, num_envs=1, backend="c")
    state = env.reset(jax.random.key(0), init_ids=[INIT])
    final, rec = experts.rollout(env, state, record=lambda s, o, a: np.asarray(a, np.float32)[0])
    assert bool(final.success[0])
    return env, np.stack(rec)


def _replay(env, actions) -> bool:
    state = env.reset(jax.random.key(0), init_ids=[INIT])
    for a in actions:
        state, _, _, done, _ = env.step(state, a[None])
        if bool(np.asarray(done)[0]):
            break
    return bool(np.asarray(state.success)[0])


def test_gripper_conventions_are_inverse():
    rng = np.random.default_rng(0)
    a = rng.uniform(-1, 1, (4, 5, 7)).astype(np.float32)
    a[..., 6] = rng.choice([-1.0, 1.0], (4, 5))
    s = standard_from_env_actions(a)
    np.testing.assert_array_equal(s[..., 6], np.where(a[..., 6] > 0, 0.0, 1.0))   # +1 closes = 0 (closed)
    np.testing.assert_array_equal(s[..., :6], a[..., :6])
    np.testing.assert_allclose(env_actions_from_standard(s), a, atol=1e-7)
    np.testing.assert_allclose(env_chunk(_CheckpointLike(), s), a, atol=1e-7)
    np.testing.assert_array_equal(env_chunk(object(), a), a)                   # env-convention policies
    with pytest.raises(ValueError, match="action_convention"):
        env_chunk(type("P", (), {"action_convention": "degrees"})(), a)


def test_policy_declares_the_training_convention():
    from dynin_jax.inference.policy import Policy
    assert Policy.action_convention == "standard"


@pytest.mark.parametrize("num_bins", [32, 256])
def test_decoded_expert_actions_replay_to_success(expert_episode, num_bins):
    env, env_actions = expert_episode
    assert np.all(_replay(env, env_actions))                              # the recording itself replays
    std = standard_from_env_actions(env_actions)
    stats = ActionStats.from_data(std)
    space = TokenSpace.tiny(action_size=num_bins)
    tokens = tokenize_with_stats(std, stats, num_bins, space)
    decoded = detokenize_with_stats(tokens, stats, num_bins, space)         # what policy.act returns
    assert decoded.shape == std.shape
    np.testing.assert_allclose(decoded[:, 6], std[:, 6], atol=1.0 / num_bins)  # gripper: bin centres near 0 / 1
    assert _replay(env, env_chunk(_CheckpointLike(), decoded))
    assert not _replay(env, np.clip(decoded, -1, 1))                         # the gripper never closes right
