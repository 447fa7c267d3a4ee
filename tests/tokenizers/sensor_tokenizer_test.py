"""Sensor tokenizer vs. an independent re-implementation of eqs. sensor_normalization / sensor_binning."""

import math

import numpy as np
import pytest

from dynin_jax.tokenizers import sensor as S
from dynin_jax.tokens import TokenSpace

SPACE = TokenSpace.dynin_omni()  # two sensor blocks of 256
TINY = TokenSpace.tiny()  # two sensor blocks of 32


def ref_sensor_tokens(window, low, high, B, start, eps=1e-8):
    out = []
    for h in range(window.shape[0]):
        for j in range(window.shape[1]):
            s = 2.0 * (float(window[h, j]) - low[j]) / max(high[j] - low[j], eps) - 1.0
            s = min(max(s, -1.0), 1.0)
            out.append(start + min(max(math.floor(B * (s + 1.0) / 2.0), 0), B - 1))
    return out


def ref_interp(values, t_values, t_obs):
    out = np.zeros((len(t_obs), values.shape[1]))
    for i, t in enumerate(t_obs):
        if t <= t_values[0]:
            out[i] = values[0]
        elif t >= t_values[-1]:
            out[i] = values[-1]
        else:
            k = 0
            while t_values[k + 1] < t:
                k += 1
            w = (t - t_values[k]) / (t_values[k + 1] - t_values[k])
            out[i] = (1 - w) * values[k] + w * values[k + 1]
    return out


def _spec(m=1, B=32, d=6, seed=0):
    rng = np.random.default_rng(seed)
    low = rng.uniform(-20, -1, d)
    high = low + rng.uniform(1, 40, d)
    return S.SensorSpec(name="force_torque", type_index=m, num_bins=B, low=tuple(low), high=tuple(high))


@pytest.mark.parametrize("m,B", [(0, 256), (1, 32), (1, 7)])
def test_tokenize_sensor_matches_reference(m, B):
    spec = _spec(m, B, seed=B)
    rng = np.random.default_rng(m)
    low, high = np.array(spec.low), np.array(spec.high)
    win = rng.uniform(low - 0.5 * (high - low), high + 0.5 * (high - low), size=(4, 6))
    tok = S.tokenize_sensor(win, spec, SPACE)
    assert tok.dtype == np.int32 and tok.shape == (24,)
    assert tok.tolist() == ref_sensor_tokens(win, spec.low, spec.high, B, SPACE.sensor_starts[m])
    lo_id, hi_id = SPACE.range(4 + m)
    assert ((tok >= lo_id) & (tok < lo_id + B) & (tok < hi_id)).all()
    back = S.detokenize_sensor(tok, spec, SPACE, dim=6)
    assert back.shape == (4, 6)
    assert (np.abs(back - np.clip(win, low, high)) <= (high - low) / B / 2 + 1e-5).all()


def test_sensor_hand_computed_and_degenerate():
    spec = S.SensorSpec(name="tactile", type_index=0, num_bins=4, low=(-1.0, 3.0), high=(1.0, 3.0))
    # channel 0: 0.49 -> bin 2; channel 1 degenerate (u == l): 3.0 -> bin 0, 3.0 + 0.3e-8 -> norm -0.4 -> bin 1
    tok = S.tokenize_sensor([[0.49, 3.0], [-5.0, 3.0 + 0.3e-8]], spec, TINY)
    start = TINY.sensor_starts[0]
    assert tok.tolist() == [start + 2, start + 0, start + 0, start + 1]
    back = S.detokenize_sensor(tok, spec, TINY, dim=2)
    np.testing.assert_allclose(back, [[0.25, 3.0], [-0.75, 3.0]], atol=1e-6)


def test_resample_matches_reference():
    rng = np.random.default_rng(5)
    t_values = np.cumsum(rng.uniform(0.01, 0.1, size=30))
    values = rng.normal(size=(30, 3))
    t_obs = np.concatenate([[t_values[0] - 1.0], rng.uniform(t_values[0], t_values[-1], 8), t_values[[3, 10]],
                            [t_values[-1] + 0.5]])
    got = S.resample_to_timestamps(values, t_values, t_obs)
    assert got.shape == (12, 3)
    np.testing.assert_allclose(got, ref_interp(values, t_values, t_obs), atol=1e-12)
    np.testing.assert_allclose(got[0], values[0])  # clamped before the first sample
    np.testing.assert_allclose(got[-1], values[-1])  # and after the last
    np.testing.assert_allclose(got[9:11], values[[3, 10]])  # exact sample times
    # halfway between two samples is their mean
    mid = S.resample_to_timestamps(values, t_values, [(t_values[4] + t_values[5]) / 2])
    np.testing.assert_allclose(mid[0], (values[4] + values[5]) / 2, atol=1e-12)


def test_resample_then_tokenize_pipeline():
    spec = _spec(0, 32, d=2)
    t = np.linspace(0.0, 1.0, 11)
    vals = np.stack([np.linspace(spec.low[0], spec.high[0], 11), np.full(11, spec.low[1])], axis=-1)
    win = S.resample_to_timestamps(vals, t, [0.05, 0.5, 0.95])
    tok = S.tokenize_sensor(win, spec, SPACE)
    assert tok.tolist() == ref_sensor_tokens(win, spec.low, spec.high, 32, SPACE.sensor_starts[0])


def test_sensor_spec_json_and_from_data():
    rng = np.random.default_rng(2)
    data = rng.normal(size=(101, 3)) * [1.0, 5.0, 0.1]
    spec = S.SensorSpec.from_data("ft", 1, 64, data)
    for j in range(3):
        assert spec.low[j] == pytest.approx(np.quantile(data[:, j], 0.01))
        assert spec.high[j] == pytest.approx(np.quantile(data[:, j], 0.99))
    assert S.SensorSpec.from_json(spec.to_json()) == spec
    assert spec.dim == 3


@pytest.mark.parametrize("kwargs,match", [
    (dict(name="", type_index=0, num_bins=4, low=(0.0,), high=(1.0,)), "SensorSpec.name"),
    (dict(name="x", type_index=-1, num_bins=4, low=(0.0,), high=(1.0,)), "type_index=-1"),
    (dict(name="x", type_index=0, num_bins=0, low=(0.0,), high=(1.0,)), "num_bins=0"),
    (dict(name="x", type_index=0, num_bins=4, low=(0.0, 0.0), high=(1.0,)), "len\\(high\\) 1 != len\\(low\\) 2"),
    (dict(name="x", type_index=0, num_bins=4, low=(math.nan,), high=(1.0,)), "low\\[0\\]"),
    (dict(name="x", type_index=0, num_bins=4, low=(2.0,), high=(1.0,)), "high\\[0\\]"),
])
def test_sensor_spec_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        S.SensorSpec(**kwargs)


def test_sensor_errors():
    spec = _spec(1, 32)
    with pytest.raises(ValueError, match="type_index=2 but the token space has 2 sensor blocks"):
        S.tokenize_sensor(np.zeros((2, 6)), S.SensorSpec("a", 2, 4, (0.0,) * 6, (1.0,) * 6), SPACE)
    with pytest.raises(ValueError, match="num_bins=33 must be in \\[1, sensor_block_sizes\\[1\\]=32\\]"):
        S.tokenize_sensor(np.zeros((2, 6)), S.SensorSpec("a", 1, 33, (0.0,) * 6, (1.0,) * 6), TINY)
    with pytest.raises(ValueError, match="window last dim 5 != len\\(low\\) 6"):
        S.tokenize_sensor(np.zeros((2, 5)), spec, SPACE)
    w = np.zeros((2, 6))
    w[1, 4] = np.nan
    with pytest.raises(ValueError, match="window contain NaN at index \\(1, 4\\)"):
        S.tokenize_sensor(w, spec, SPACE)
    tok = S.tokenize_sensor(np.zeros((2, 6)), spec, SPACE)
    with pytest.raises(ValueError, match="length 11 is not divisible by dim 6"):
        S.detokenize_sensor(tok[:11], spec, SPACE, dim=6)
    with pytest.raises(ValueError, match="dim=4 != len\\(low\\) 6"):
        S.detokenize_sensor(tok[:8], spec, SPACE, dim=4)
    bad = tok.copy()
    bad[3] = SPACE.sensor_starts[0]  # an id of the other sensor block
    with pytest.raises(ValueError, match=f"contain id {SPACE.sensor_starts[0]} at index 3, outside the active"):
        S.detokenize_sensor(bad, spec, SPACE, dim=6)
    with pytest.raises(ValueError, match="t_values must be strictly increasing"):
        S.resample_to_timestamps(np.zeros((3, 1)), [0.0, 1.0, 1.0], [0.5])
    with pytest.raises(ValueError, match="t_values shape"):
        S.resample_to_timestamps(np.zeros((3, 1)), [0.0, 1.0], [0.5])
