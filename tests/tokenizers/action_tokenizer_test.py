"""Action tokenizer vs. an independent scalar re-implementation of the paper's equations."""

import json
import math

import numpy as np
import pytest

from dynin_jax.tokenizers import action as A
from dynin_jax.tokens import TokenSpace

SPACE = TokenSpace.dynin_omni()
TINY = TokenSpace.tiny()


# ---- scalar reference (explicit loops, python floats) -------------------------------------------
def ref_norm(a, l, u, eps=1e-8):
    x = 2.0 * (a - l) / max(u - l, eps) - 1.0
    return min(max(x, -1.0), 1.0)


def ref_bin(x, B):
    return min(max(math.floor(B * (x + 1.0) / 2.0), 0), B - 1)


def ref_centre(b, B):
    return 2.0 * (b + 0.5) / B - 1.0


def ref_unnorm(x, l, u):
    return l + (x + 1.0) / 2.0 * (u - l)


def ref_tokenize(actions, low, high, B, start, zero_dims=()):
    H, d = actions.shape
    out = []
    for h in range(H):
        for j in range(d):
            a = 0.0 if j in zero_dims else float(actions[h, j])
            out.append(start + ref_bin(ref_norm(a, float(low[j]), float(high[j])), B))
    return out


def ref_detokenize(tokens, low, high, B, start, d, zero_dims=()):
    H = len(tokens) // d
    out = np.zeros((H, d))
    for h in range(H):
        for j in range(d):
            b = int(tokens[h * d + j]) - start
            out[h, j] = 0.0 if j in zero_dims else ref_unnorm(ref_centre(b, B), float(low[j]), float(high[j]))
    return out


def _random_case(rng, H=5, d=7):
    low = rng.uniform(-2, 0, size=d)
    high = low + rng.uniform(0.1, 3, size=d)
    # about a third of the values fall outside [low, high] to exercise clipping
    acts = rng.uniform(low - 0.5 * (high - low), high + 0.5 * (high - low), size=(H, d))
    return acts, low, high


# ---- elementwise helpers ------------------------------------------------------------------------
@pytest.mark.parametrize("B", [32, 256])
def test_tokenize_matches_reference(B):
    rng = np.random.default_rng(B)
    for _ in range(5):
        acts, low, high = _random_case(rng)
        assert ((acts < low) | (acts > high)).any()
        got = A.tokenize_actions(acts, low, high, B, SPACE)
        assert got.dtype == np.int32 and got.shape == (35,)
        assert got.tolist() == ref_tokenize(acts, low, high, B, SPACE.action_start)
        back = A.detokenize_actions(got, low, high, B, SPACE, action_dim=7)
        np.testing.assert_allclose(back, ref_detokenize(got, low, high, B, SPACE.action_start, 7), rtol=1e-6,
                                   atol=1e-6)


@pytest.mark.parametrize("B", [32, 256])
def test_helpers_match_reference(B):
    rng = np.random.default_rng(7 + B)
    acts, low, high = _random_case(rng, H=40, d=3)
    norm = A.normalize_actions(acts, low, high)
    bins = A.actions_to_bins(norm, B)
    for h in range(40):
        for j in range(3):
            assert norm[h, j] == pytest.approx(ref_norm(acts[h, j], low[j], high[j]), abs=1e-12)
            assert bins[h, j] == ref_bin(ref_norm(acts[h, j], low[j], high[j]), B)
    b = np.arange(B)
    np.testing.assert_allclose(A.bins_to_normalized(b, B), [ref_centre(int(i), B) for i in b], atol=1e-12)
    x = rng.uniform(-1, 1, size=(6, 3))
    un = A.unnormalize_actions(x, low, high)
    for h in range(6):
        for j in range(3):
            assert un[h, j] == pytest.approx(ref_unnorm(x[h, j], low[j], high[j]), abs=1e-12)


@pytest.mark.parametrize("B", [4, 32, 256])
def test_exact_bin_edges(B):
    # normalized value at the lower edge of bin k is 2k/B - 1 -> bin k; the top edge +1 -> B - 1
    k = np.arange(B + 1)
    edges = 2.0 * k / B - 1.0
    assert A.actions_to_bins(edges, B).tolist() == [min(int(i), B - 1) for i in k]
    # just below an interior edge lands in the bin beneath it
    below = edges[1:-1] - 1e-9
    assert A.actions_to_bins(below, B).tolist() == list(range(B - 1))
    # the same edges reached through raw actions with l=-3, u=5 (range 8: exact in binary)
    raw = -3.0 + (edges + 1.0) / 2.0 * 8.0
    toks = A.tokenize_actions(raw[:, None], [-3.0], [5.0], B, SPACE)
    assert (toks - SPACE.action_start).tolist() == [min(int(i), B - 1) for i in k]


def test_hand_computed_b4():
    # B=4, l=-1, u=1: a=0.49 -> (0.49+1)*2 = 2.98 -> bin 2; bin 2 decodes to 2*(2.5)/4-1 = 0.25
    tok = A.tokenize_actions([[0.49]], [-1.0], [1.0], 4, SPACE)
    assert tok.tolist() == [SPACE.action_start + 2]
    assert A.detokenize_actions(tok, [-1.0], [1.0], 4, SPACE, action_dim=1).tolist() == [[0.25]]
    # clipping: far outside -> first / last bin; a=1 (top edge) -> bin B-1; a=-1 -> bin 0
    tok = A.tokenize_actions([[-7.0], [7.0], [1.0], [-1.0], [0.0]], [-1.0], [1.0], 4, SPACE)
    assert (tok - SPACE.action_start).tolist() == [0, 3, 3, 0, 2]
    # l=0, u=10, B=5: a=3.9 -> norm -0.22 -> floor(5*0.78/2)=1 ; decode -> 0 + (2*1.5/5)*... = 3.0
    tok = A.tokenize_actions([[3.9]], [0.0], [10.0], 5, SPACE)
    assert tok.tolist() == [SPACE.action_start + 1]
    assert A.detokenize_actions(tok, [0.0], [10.0], 5, SPACE, action_dim=1)[0, 0] == pytest.approx(3.0)


def test_degenerate_range_uses_eps_floor():
    # u == l: denominator max(0, eps) = eps; a == l -> -1 -> bin 0; a slightly above -> clipped to +1
    eps = 1e-8
    acts = np.array([[2.0, 2.0 + 0.3e-8, 2.0 + 1e-6, 1.0]]).T  # [4, 1]
    norm = A.normalize_actions(acts, [2.0], [2.0], eps=eps)
    want = [ref_norm(float(a), 2.0, 2.0, eps) for a in acts[:, 0]]
    np.testing.assert_allclose(norm[:, 0], want, atol=1e-9)
    assert norm[:, 0].tolist() == pytest.approx([-1.0, -0.4, 1.0, -1.0])
    tok = A.tokenize_actions(acts, [2.0], [2.0], 32, SPACE)
    assert (tok - SPACE.action_start).tolist() == [0, 9, 31, 0]  # 32 * 0.6 / 2 = 9.6
    # decoding a degenerate channel returns l for every bin
    back = A.detokenize_actions(tok, [2.0], [2.0], 32, SPACE, action_dim=1)
    assert back[:, 0].tolist() == [2.0] * 4
    # a larger eps changes the scale: (a - l) / eps with eps=1e-6
    norm = A.normalize_actions(np.array([[2.0 + 0.25e-6]]), [2.0], [2.0], eps=1e-6)
    assert norm[0, 0] == pytest.approx(-0.5)


def test_jnp_helpers_match_numpy():
    jnp = pytest.importorskip("jax.numpy")
    rng = np.random.default_rng(3)
    acts, low, high = _random_case(rng, H=4, d=7)
    n_np = A.normalize_actions(acts, low, high)
    n_j = A.normalize_actions(jnp.asarray(acts, jnp.float32), jnp.asarray(low, jnp.float32),
                              jnp.asarray(high, jnp.float32))
    assert isinstance(n_j, type(jnp.zeros(1)))
    np.testing.assert_allclose(np.asarray(n_j), n_np, atol=1e-5)
    b_j = A.actions_to_bins(jnp.asarray(n_np, jnp.float32), 256)
    assert b_j.dtype == jnp.int32
    # float32 vs float64 rounding may move a value sitting on an edge by one bin
    assert np.abs(np.asarray(b_j) - A.actions_to_bins(n_np, 256)).max() <= 1
    c = A.bins_to_normalized(jnp.arange(4), 4)
    np.testing.assert_allclose(np.asarray(c), [-0.75, -0.25, 0.25, 0.75], atol=1e-7)
    u = A.unnormalize_actions(c, jnp.asarray([0.0]), jnp.asarray([8.0]))
    np.testing.assert_allclose(np.asarray(u), [1.0, 3.0, 5.0, 7.0], atol=1e-6)


# ---- layout and round trips ---------------------------------------------------------------------
def test_time_major_order():
    H, d, B = 5, 7, 256
    low, high = np.zeros(d), np.full(d, float(H * d))
    # value h*7+j + 0.5 sits in a unique bin per (h, j) and the bins increase with h*7+j
    acts = np.arange(H * d, dtype=np.float64).reshape(H, d) + 0.5
    tok = A.tokenize_actions(acts, low, high, B, SPACE)
    for h in range(H):
        for j in range(d):
            assert tok[h * d + j] == SPACE.action_start + ref_bin(ref_norm(acts[h, j], 0.0, 35.0), B)
    assert (np.diff(tok) > 0).all()
    back = A.detokenize_actions(tok, low, high, B, SPACE, action_dim=d)
    assert back.shape == (H, d)
    assert np.abs(back - acts).max() <= 35.0 / B / 2 + 1e-6


@pytest.mark.parametrize("B", [32, 256])
def test_round_trip_within_half_bin(B):
    rng = np.random.default_rng(100 + B)
    acts, low, high = _random_case(rng, H=5, d=7)
    acts_b = np.stack([acts, _random_case(rng)[0]])  # [2, 5, 7] batched
    tok = A.tokenize_actions(acts_b, low, high, B, SPACE)
    assert tok.shape == (2, 35) and tok.dtype == np.int32
    for i in range(2):
        assert tok[i].tolist() == A.tokenize_actions(acts_b[i], low, high, B, SPACE).tolist()
    back = A.detokenize_actions(tok, low, high, B, SPACE, action_dim=7)
    assert back.shape == (2, 5, 7)
    clipped = np.clip(acts_b, low, high)
    half = (high - low) / B / 2
    assert (np.abs(back - clipped) <= half + 1e-6).all()


def test_with_stats_gripper_and_zero_dims():
    rng = np.random.default_rng(0)
    N = 500
    data = rng.normal(size=(N, 7)) * [0.1, 0.2, 0.3, 1.0, 1.0, 1.0, 0.0]
    data[:, 6] = rng.integers(0, 2, size=N)  # absolute gripper in {0, 1}
    data[:, 4] = 0.25  # constant motion channel
    stats = A.ActionStats.from_data(data)
    assert stats.zero_dims == (4,) and stats.gripper_dims == (6,)
    assert (stats.low[6], stats.high[6]) == (0.0, 1.0)
    chunk = data[:5].copy()
    chunk[0, 6], chunk[1, 6] = 0.0, 1.0
    tok = A.tokenize_with_stats(chunk, stats, 32, SPACE)
    # the gripper is binned with bounds (0, 1): 0 -> bin 0, 1 -> bin 31
    assert tok[0 * 7 + 6] == SPACE.action_start and tok[1 * 7 + 6] == SPACE.action_start + 31
    # zero dim: tokenized as the value 0 (here below low=0.25 -> bin 0)
    assert tok[0 * 7 + 4] == SPACE.action_start + ref_bin(ref_norm(0.0, 0.25, 0.25), 32)
    back = A.detokenize_with_stats(tok, stats, 32, SPACE)
    assert (back[:, 4] == 0).all()
    np.testing.assert_allclose(back[:2, 6], [0.5 / 32, 1 - 0.5 / 32], atol=1e-6)
    motion = [0, 1, 2, 3, 5]
    lo, hi = np.array(stats.low), np.array(stats.high)
    err = np.abs(back - np.clip(chunk, lo, hi))[:, motion]
    assert (err <= ((hi - lo) / 64)[motion] + 1e-6).all()
    # zero dims may hold NaN (unused channels): dropped before the finiteness check
    chunk[2, 4] = np.nan
    assert A.tokenize_with_stats(chunk, stats, 32, SPACE)[2 * 7 + 4] == tok[2 * 7 + 4]


def test_action_stats_from_data_and_json():
    rng = np.random.default_rng(1)
    data = rng.standard_normal((257, 8)) * np.arange(1, 9)
    data[:, 2] = 1.5
    data[:, 7] = rng.uniform(0, 1, 257)
    stats = A.ActionStats.from_data(data, q_low=0.05, q_high=0.9, gripper_dims=(7,))
    assert stats.dim == 8
    for j in range(7):
        assert stats.low[j] == pytest.approx(np.quantile(data[:, j], 0.05))
        assert stats.high[j] == pytest.approx(np.quantile(data[:, j], 0.9))
    assert (stats.low[7], stats.high[7]) == (0.0, 1.0)
    assert stats.zero_dims == (2,)
    text = stats.to_json()
    assert json.loads(text)["zero_dims"] == [2]
    again = A.ActionStats.from_json(text)
    assert again == stats and isinstance(again.low, tuple)
    assert A.ActionStats.from_dict(stats.to_dict()) == stats
    # default quantiles are q01 / q99
    s = A.ActionStats.from_data(data[:, :7], gripper_dims=())
    assert s.high[0] == pytest.approx(np.quantile(data[:, 0], 0.99))
    assert s.low[3] == pytest.approx(np.quantile(data[:, 3], 0.01))


def test_action_stats_forces_gripper_bounds():
    s = A.ActionStats(low=(-1.0,) * 7, high=(1.0,) * 6 + (5.0,))
    assert s.low[6] == 0.0 and s.high[6] == 1.0 and s.low[0] == -1.0


# ---- errors -------------------------------------------------------------------------------------
@pytest.mark.parametrize("kwargs,match", [
    (dict(low=(0.0,) * 3, high=(1.0,) * 2, gripper_dims=()), "len\\(high\\) 2 != len\\(low\\) 3"),
    (dict(low=(0.0, math.nan), high=(1.0, 1.0), gripper_dims=()), "ActionStats.low\\[1\\]"),
    (dict(low=(0.0, 0.0), high=(1.0, math.inf), gripper_dims=()), "ActionStats.high\\[1\\]"),
    (dict(low=(0.0,) * 3, high=(1.0,) * 3), "gripper_dims entry 6"),
    (dict(low=(0.0,) * 7, high=(1.0,) * 7, zero_dims=(7,)), "zero_dims entry 7"),
    (dict(low=(0.0,) * 7, high=(1.0,) * 7, zero_dims=(6,)), "gripper_dims and zero_dims"),
    (dict(low=(1.0, 0.0), high=(0.0, 1.0), gripper_dims=()), "high\\[0\\]"),
])
def test_action_stats_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        A.ActionStats(**kwargs)


def test_action_stats_dict_errors():
    with pytest.raises(ValueError, match="unknown keys \\['bogus'\\]"):
        A.ActionStats.from_dict({"low": [0], "high": [1], "gripper_dims": [], "bogus": 1})
    with pytest.raises(ValueError, match="missing keys \\['high'\\]"):
        A.ActionStats.from_dict({"low": [0]})
    with pytest.raises(ValueError, match="gripper_dims"):
        A.ActionStats.from_data(np.zeros((4, 3)))
    with pytest.raises(ValueError, match="actions contain NaN"):
        A.ActionStats.from_data(np.full((4, 7), np.nan))


def test_tokenize_errors():
    acts = np.zeros((5, 6))
    with pytest.raises(ValueError, match="actions last dim 6 != len\\(low\\) 7"):
        A.tokenize_actions(acts, np.zeros(7), np.ones(7), 32, SPACE)
    with pytest.raises(ValueError, match="len\\(high\\) 5 != len\\(low\\) 6"):
        A.tokenize_actions(acts, np.zeros(6), np.ones(5), 32, SPACE)
    bad = np.zeros((5, 7))
    bad[3, 2] = np.nan
    with pytest.raises(ValueError, match="actions contain NaN at index \\(3, 2\\)"):
        A.tokenize_actions(bad, np.zeros(7), np.ones(7), 32, SPACE)
    bad[3, 2] = -np.inf
    with pytest.raises(ValueError, match="actions contain inf at index \\(3, 2\\)"):
        A.tokenize_actions(bad, np.zeros(7), np.ones(7), 32, SPACE)
    for nb in (0, 257):
        with pytest.raises(ValueError, match=f"num_bins={nb} must be in \\[1, action_size=256\\]"):
            A.tokenize_actions(np.zeros((5, 7)), np.zeros(7), np.ones(7), nb, SPACE)
    with pytest.raises(ValueError, match="num_bins=65 must be in \\[1, action_size=64\\]"):
        A.tokenize_actions(np.zeros((5, 7)), np.zeros(7), np.ones(7), 65, TINY)
    with pytest.raises(ValueError, match="actions must be \\[H, d\\]"):
        A.tokenize_actions(np.zeros(7), np.zeros(7), np.ones(7), 32, SPACE)
    with pytest.raises(ValueError, match="zero_dims entry 9"):
        A.tokenize_actions(np.zeros((5, 7)), np.zeros(7), np.ones(7), 32, SPACE, zero_dims=(9,))


def test_detokenize_errors():
    low, high = np.zeros(7), np.ones(7)
    ok = np.full(35, SPACE.action_start + 3)
    with pytest.raises(ValueError, match="tokens length 34 is not divisible by action_dim 7"):
        A.detokenize_actions(ok[:34], low, high, 32, SPACE, action_dim=7)
    with pytest.raises(ValueError, match="action_dim=6 != len\\(low\\) 7"):
        A.detokenize_actions(ok[:30], low, high, 32, SPACE, action_dim=6)
    for bad_id, pos in ((SPACE.action_start + 32, 4), (SPACE.action_start - 1, 0), (5, 34)):
        t = ok.copy()
        t[pos] = bad_id
        with pytest.raises(ValueError, match=f"tokens contain id {bad_id} at index {pos}, outside the active"):
            A.detokenize_actions(t, low, high, 32, SPACE, action_dim=7)
    # id in the reserved block but beyond the active B_A bins of this stage
    t = ok.reshape(1, 35).copy()
    t[0, 10] = SPACE.action_start + 200
    with pytest.raises(ValueError, match="at index \\(0, 10\\)"):
        A.detokenize_actions(t, low, high, 32, SPACE, action_dim=7)
    assert A.detokenize_actions(t, low, high, 256, SPACE, action_dim=7).shape == (1, 5, 7)
    with pytest.raises(ValueError, match="num_bins=300"):
        A.detokenize_actions(ok, low, high, 300, SPACE, action_dim=7)
    with pytest.raises(ValueError, match="integer ids"):
        A.detokenize_actions(ok.astype(np.float32), low, high, 32, SPACE, action_dim=7)
