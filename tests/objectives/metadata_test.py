"""Trajectory metadata: chunk jerk (eq. trajectory_jerk) and the metadata text format."""

import math

import numpy as np
import pytest

from dynin_jax.objectives import DT_LIBERO, ROLLOUT_DEFAULTS, chunk_jerk, metadata_text, rollout_metadata_text


def np_jerk(u, dt, delta):
    H, D = u.shape
    y = np.zeros_like(u)
    for h in range(H):
        y[h] = u[: h + 1].sum(0) if delta else u[h]
    norms = []
    for h in range(3, H):
        j = [(y[h, d] - 3 * y[h - 1, d] + 3 * y[h - 2, d] - y[h - 3, d]) / dt ** 3 for d in range(D)]
        norms.append(math.sqrt(sum(v * v for v in j)))
    return sum(norms) / len(norms)


@pytest.mark.parametrize("seed,H,delta,dt", [(0, 5, True, 0.05), (1, 5, False, 0.05), (2, 8, True, 1 / 15),
                                             (3, 4, False, 0.1)])
def test_chunk_jerk_matches_loops(seed, H, delta, dt):
    u = np.random.default_rng(seed).uniform(-1, 1, (H, 6))
    np.testing.assert_allclose(chunk_jerk(u, dt, delta=delta), np_jerk(u, dt, delta), rtol=1e-12)


def test_chunk_jerk_hand_cases():
    c = 1e-4
    y = np.zeros((5, 6))
    y[:, 0] = c * np.arange(5) ** 3  # third difference of h^3 is 6
    # absolute: j_3 = j_4 = 6c / dt^3 = 6e-4 / 1.25e-4 = 4.8
    assert chunk_jerk(y, DT_LIBERO, delta=False) == pytest.approx(4.8)
    u = np.diff(y, axis=0, prepend=0.0)  # deltas whose cumulative sum is y
    assert chunk_jerk(u, DT_LIBERO, delta=True) == pytest.approx(4.8)
    # constant deltas -> linear path -> zero jerk
    assert chunk_jerk(np.full((5, 6), 0.3), delta=True) == pytest.approx(0.0, abs=1e-6)


def test_chunk_jerk_errors():
    with pytest.raises(ValueError, match="H >= 4"):
        chunk_jerk(np.zeros((3, 6)))
    with pytest.raises(ValueError, match=r"\[H, 6\]"):
        chunk_jerk(np.zeros((5, 7)))
    with pytest.raises(ValueError, match="NaN"):
        chunk_jerk(np.full((5, 6), np.nan))
    with pytest.raises(ValueError, match="dt"):
        chunk_jerk(np.zeros((5, 6)), dt=0.0)


def test_metadata_text_format():
    assert metadata_text(123.44, 200, True) == "Action-Chunk Jerk: 123.4; Trajectory Steps: 200; Success: true"
    assert metadata_text(0.0, 87, False) == "Action-Chunk Jerk: 0.0; Trajectory Steps: 87; Success: false"
    assert ROLLOUT_DEFAULTS == {"jerk": 300.0, "steps": 200, "success": True}
    assert rollout_metadata_text() == "Action-Chunk Jerk: 300.0; Trajectory Steps: 200; Success: true"
    assert rollout_metadata_text(steps=150) == "Action-Chunk Jerk: 300.0; Trajectory Steps: 150; Success: true"


@pytest.mark.parametrize("args,match", [((float("nan"), 200, True), "jerk"), ((-1.0, 200, True), "jerk"),
                                        ((1.0, 2.5, True), "steps"), ((1.0, -3, True), "steps"),
                                        ((1.0, 200, "yes"), "success")])
def test_metadata_text_errors(args, match):
    with pytest.raises(ValueError, match=match):
        metadata_text(*args)


def test_rollout_metadata_unknown_field():
    with pytest.raises(ValueError, match="unknown fields"):
        rollout_metadata_text(speed=1)
