"""Generated episodes and per-objective example drawing."""

import numpy as np
import pytest

from dynin_jax.data.episodes import Episode
from dynin_jax.data.samples import ExampleSampler, compute_action_stats, tokenize_episode
from dynin_jax.data.synthetic import COLORS, generate_dataset
from dynin_jax.tokenizers.action import (normalize_with_stats,
                                         tokenize_with_stats)
from dynin_jax.tokenizers.text import ByteTokenizer
from dynin_jax.tokenizers.vision import ColorGridTokenizer
from dynin_jax.tokens import TokenSpace


@pytest.fixture(scope="module")
def setup():
    space = TokenSpace.tiny()
    eps = generate_dataset(3, 6, image_size=32, num_steps=12)
    vis, txt = ColorGridTokenizer(space, patch=8), ByteTokenizer(space)
    tok = [tokenize_episode(e, vis.encode, txt.encode) for e in eps]
    sampler = ExampleSampler(tok, compute_action_stats(eps), space, 32, 5, 3)
    return space, eps, tok, sampler


def test_generated_episodes_are_goal_directed(setup):
    _, eps, _, _ = setup
    for ep in eps:
        assert ep.images.shape == (13, 32, 32, 3) and ep.actions.shape == (12, 7)
        assert any(c in ep.instruction for c in COLORS)
        np.testing.assert_array_equal(ep.actions[:, 2:6], 0.0)      # unused dims are constant zero
        assert set(np.unique(ep.actions[:, 6])) <= {0.0, 1.0}       # absolute gripper
    assert generate_dataset(3, 6, image_size=32, num_steps=12)[0].instruction == eps[0].instruction


def test_examples_per_objective(setup):
    space, eps, tok, sampler = setup
    rng = np.random.default_rng(0)
    po = sampler.sample("po", rng)
    assert po["image"].shape == (16,) and po["actions"].shape == (35,)
    lo, hi = space.action_range(32)
    assert ((po["actions"] >= lo) & (po["actions"] < hi)).all()
    assert np.all(np.abs(po["action_norm"]) <= 1)
    wm = sampler.sample("wm", rng)
    assert wm["next_image"].shape == (16,)
    tu = sampler.sample("tu", rng)
    assert tu["frames"].shape == (3, 16)
    gp = sampler.sample("gp", rng)
    match = [i for i, t in enumerate(tok) if np.array_equal(t.image_tokens[0], gp["image"])]
    assert match and np.array_equal(tok[match[0]].image_tokens[-1], gp["goal_image"])
    with pytest.raises(ValueError, match="unknown objective"):
        sampler.sample("xx", rng)


def test_normalize_with_stats_matches_tokenization(setup):
    space, eps, _, _ = setup
    stats = compute_action_stats(eps)["synthetic_reach"]
    assert set(stats.zero_dims) == {2, 3, 4, 5}
    chunk = eps[0].actions[:5]
    norm = normalize_with_stats(chunk, stats)
    # independent reference: per channel, zero dims forced to 0, then the paper's normalisation
    ref = chunk.astype(np.float64).copy()
    ref[:, [2, 3, 4, 5]] = 0
    ref = np.clip(2 * (ref - np.array(stats.low)) / np.maximum(np.array(stats.high) - stats.low, 1e-8) - 1, -1, 1)
    np.testing.assert_allclose(norm, ref)
    bins = tokenize_with_stats(chunk, stats, 32, space) - space.action_start
    np.testing.assert_array_equal(bins, np.clip(np.floor(32 * (ref.reshape(-1) + 1) / 2), 0, 31))


def test_episode_validation():
    img = np.zeros((3, 8, 8, 3), np.uint8)
    with pytest.raises(ValueError, match="T\\+1 images"):
        Episode(img, np.zeros((3, 7), np.float32), "x")
    with pytest.raises(ValueError, match="NaN"):
        Episode(img, np.full((2, 7), np.nan, np.float32), "x")
    with pytest.raises(ValueError, match="instruction is empty"):
        Episode(img, np.zeros((2, 7), np.float32), "  ")
