"""Commitment rules against numpy references, and the jitted decode loop against a numpy simulation
of the same loop, with fake backbones (no transformer)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dynin_jax.inference import DecodeSettings, SpanSchedule, build_query, make_decoder, single_layout
from dynin_jax.inference import schedules
from dynin_jax.inference.layouts import instruction_span
from dynin_jax.tokens import Modality

from dynin_jax.inference import Backbone
from inference_fakes import (LAYOUT_CFG, NUM_BINS, SPACE, RecordingBackbone, expected_action_bins,
                             expected_vision_ids, pattern_logits, slicing_head)

RNG = np.random.default_rng(0)


# ---- numpy references ----------------------------------------------------------------------------
def np_blocks(t, block_len):
    return np.arange(t) // block_len if 0 < block_len < t else np.zeros(t, int)


def np_candidates(masked_row, block_len):
    idx = np.flatnonzero(masked_row)
    if idx.size == 0:
        return idx
    blocks = np_blocks(masked_row.size, block_len)
    return idx[blocks[idx] == blocks[idx].min()]


def np_threshold(conf, masked, tau, block_len):
    out = np.zeros_like(masked)
    for b in range(conf.shape[0]):
        cand = np_candidates(masked[b], block_len)
        if cand.size == 0:
            continue
        best = cand[np.argmax(conf[b, cand])]  # first maximum
        for i in cand:
            out[b, i] = conf[b, i] >= tau or i == best
    return out


def np_count(conf, masked, count, block_len):
    out = np.zeros_like(masked)
    for b in range(conf.shape[0]):
        cand = np_candidates(masked[b], block_len)
        order = sorted(cand, key=lambda i: (-conf[b, i], i))
        out[b, order[:int(np.broadcast_to(count, conf.shape[:1])[b])]] = True
    return out


def random_state(b=48, t=35):
    conf = RNG.uniform(0, 1, (b, t)).astype(np.float32)
    conf[:, ::5] = RNG.choice([0.5, 0.95], size=conf[:, ::5].shape)  # ties, above and below tau
    masked = RNG.uniform(size=(b, t)) < RNG.uniform(0.05, 1, (b, 1))
    masked[0] = False  # a finished row
    masked[1, :] = False
    masked[1, -1] = True  # only the last block open
    return conf, masked


# ---- commitment rules ----------------------------------------------------------------------------
@pytest.mark.parametrize("block_len", [1, 7, 35, 0, 10])
@pytest.mark.parametrize("tau", [0.9, 0.3, 1.0])
def test_threshold_commit_matches_numpy(block_len, tau):
    conf, masked = random_state()
    got = np.asarray(schedules.threshold_commit(jnp.asarray(conf), jnp.asarray(masked), tau=tau,
                                                block_len=block_len))
    np.testing.assert_array_equal(got, np_threshold(conf, masked, tau, block_len))
    has = masked.any(1)
    assert np.all(got.sum(1)[has] >= 1) and not got[~has].any()   # progress, nothing on finished rows
    assert not (got & ~masked).any()


@pytest.mark.parametrize("block_len", [0, 7])
def test_count_commit_matches_numpy(block_len):
    conf, masked = random_state()
    count = RNG.integers(1, 5, conf.shape[0])
    got = np.asarray(schedules.count_commit(jnp.asarray(conf), jnp.asarray(masked), jnp.asarray(count),
                                            block_len=block_len))
    np.testing.assert_array_equal(got, np_count(conf, masked, count, block_len))


def test_cosine_table():
    t, s = 16, 4
    want = [math.floor(t * math.cos(math.pi / 2 * (k + 1) / s)) for k in range(s)]
    want[-1] = 0
    np.testing.assert_array_equal(schedules.cosine_remaining(t, s), want)  # [14, 11, 6, 0]
    assert schedules.cosine_remaining(3, 8)[-1] == 0


# ---- the decode loop -----------------------------------------------------------------------------
PO = single_layout("po", LAYOUT_CFG)
A = PO.span("action")


def po_tokens(b):
    parts = {"image": RNG.integers(*SPACE.range(Modality.VISION), (b, LAYOUT_CFG.image_tokens)),
             "instruction": instruction_span([[65, 66, 67]] * b, LAYOUT_CFG.instruction_len, SPACE)}
    return build_query(PO, parts, SPACE, b)


def dynamic_tables():
    w = RNG.normal(0, 2.0, (PO.length, SPACE.total)).astype(np.float32)
    u = RNG.normal(0, 1.0, (PO.length, SPACE.total)).astype(np.float32)
    return w, u


def dynamic_logits_np(tokens, w, u):
    n = (tokens[:, A.slice] != SPACE.mask_id).sum(1).astype(np.float32)
    return w[None] + 0.3 * n[:, None, None] * u[None]


def dynamic_backbone(w, u):
    wj, uj = jnp.asarray(w), jnp.asarray(u)

    def forward(params, tokens):
        n = jnp.sum(tokens[:, A.slice] != SPACE.mask_id, axis=1).astype(jnp.float32)
        return wj[None] + 0.3 * n[:, None, None] * uj[None]
    return Backbone(forward=forward, head=slicing_head)


def np_decode(tokens, w, u, rule):
    """Numpy simulation: returns (tokens, commit_step, conf, evals) of the action span."""
    tokens = tokens.copy()
    b = tokens.shape[0]
    lo, hi = SPACE.action_range(NUM_BINS)
    step_out = np.full((b, A.length), -1)
    conf_out = np.zeros((b, A.length), np.float32)
    evals = np.zeros(b, int)
    for k in range(A.length):
        masked = tokens[:, A.slice] == SPACE.mask_id
        if not masked.any():
            break
        logits = dynamic_logits_np(tokens, w, u)[:, A.slice, lo:hi].astype(np.float64)
        p = np.exp(logits - logits.max(-1, keepdims=True))
        p /= p.sum(-1, keepdims=True)
        ids = logits.argmax(-1)
        conf = np.take_along_axis(p, ids[..., None], -1)[..., 0].astype(np.float32)
        commit = rule(conf, masked) & masked
        evals[masked.any(1)] = k + 1
        tokens[:, A.slice] = np.where(commit, ids + lo, tokens[:, A.slice])
        step_out[commit] = k
        conf_out[commit] = conf[commit]
    return tokens, step_out, conf_out, evals


@pytest.mark.parametrize("preset,block_len", [("bl7", 7), ("bl35", 35)])
def test_threshold_decode_matches_numpy_loop(preset, block_len):
    w, u = dynamic_tables()
    tokens = po_tokens(6)
    tau = 0.5
    settings = DecodeSettings(action=SpanSchedule("threshold", tau=tau, block_len=block_len), cache="none")
    r = make_decoder(dynamic_backbone(w, u), PO, SPACE, settings, num_bins=NUM_BINS)(None, tokens, jax.random.key(0))
    want_tok, want_step, want_conf, want_evals = np_decode(
        tokens, w, u, lambda c, m: np_threshold(c, m, tau, block_len))
    np.testing.assert_array_equal(np.asarray(r.tokens), want_tok)
    np.testing.assert_array_equal(np.asarray(r.spans["action"].commit_step), want_step)
    np.testing.assert_allclose(np.asarray(r.spans["action"].confidence), want_conf, rtol=1e-5)
    np.testing.assert_array_equal(np.asarray(r.evals), want_evals)
    assert int(r.loop_evals) == want_evals.max() < A.length  # parallel commits happened
    probs = np.asarray(r.spans["action"].probs)
    np.testing.assert_allclose(probs.sum(-1), 1.0, rtol=1e-5)  # base distributions at the commit step
    np.testing.assert_allclose(np.take_along_axis(probs, (want_tok[:, A.slice] - SPACE.action_start)[..., None],
                                                  -1)[..., 0], want_conf, rtol=1e-5)


def test_blocks_are_decoded_left_to_right():
    w, u = dynamic_tables()
    w[:, SPACE.action_start:SPACE.action_start + NUM_BINS] *= np.linspace(0.2, 3.0, PO.length)[:, None]  # later = surer
    settings = DecodeSettings.preset("bl7", cache="none")
    r = make_decoder(dynamic_backbone(w, u), PO, SPACE, settings, num_bins=NUM_BINS)(None, po_tokens(3), jax.random.key(0))
    steps = np.asarray(r.spans["action"].commit_step).reshape(3, 5, 7)
    assert np.all(steps.max(-1)[:, :-1] < steps.min(-1)[:, 1:])
    assert np.all(steps >= 0)


def test_tau_one_block_one_is_one_token_per_step():
    w, u = dynamic_tables()
    tokens = po_tokens(2)
    thr = DecodeSettings(action=SpanSchedule("threshold", tau=1.0, block_len=1), cache="none")
    base = DecodeSettings(action=SpanSchedule("base", tokens_per_step=1, block_len=1), cache="none")
    r1 = make_decoder(dynamic_backbone(w, u), PO, SPACE, thr, num_bins=NUM_BINS)(None, tokens, jax.random.key(0))
    r2 = make_decoder(dynamic_backbone(w, u), PO, SPACE, base, num_bins=NUM_BINS)(None, tokens, jax.random.key(0))
    np.testing.assert_array_equal(np.asarray(r1.tokens), np.asarray(r2.tokens))
    for r in (r1, r2):
        np.testing.assert_array_equal(np.asarray(r.spans["action"].commit_step), np.tile(np.arange(A.length), (2, 1)))
        np.testing.assert_array_equal(np.asarray(r.evals), [A.length] * 2)
    want, *_ = np_decode(tokens, w, u, lambda c, m: np_count(c, m, 1, 1))
    np.testing.assert_array_equal(np.asarray(r1.tokens), want)


def test_vocab_restriction_and_cosine_counts():
    fake = RecordingBackbone(pattern_logits)
    gp = single_layout("gp", LAYOUT_CFG)
    settings = DecodeSettings(vision=SpanSchedule("cosine", steps=4), cache="none")
    parts = {"image": RNG.integers(*SPACE.range(Modality.VISION), (2, 16)),
             "instruction": instruction_span([[70, 71]] * 2, LAYOUT_CFG.instruction_len, SPACE)}
    r = make_decoder(fake.backbone, gp, SPACE, settings, num_bins=NUM_BINS)(
        None, build_query(gp, parts, SPACE, 2), jax.random.key(0))
    g = gp.span("goal_image")
    np.testing.assert_array_equal(np.asarray(r.spans["goal_image"].tokens)[0], expected_vision_ids(np.arange(g.start, g.stop)))
    commits_per_step = np.bincount(np.asarray(r.spans["goal_image"].commit_step)[0], minlength=4)
    np.testing.assert_array_equal(commits_per_step, [2, 3, 5, 6])   # 16 -> 14 -> 11 -> 6 -> 0
    assert r.spans["goal_image"].probs is None
    assert len(fake.calls) == 4

    po_r = make_decoder(fake.backbone, PO, SPACE, DecodeSettings.preset("bl35", cache="none"), num_bins=NUM_BINS)(
        None, po_tokens(2), jax.random.key(0))
    got = np.asarray(po_r.spans["action"].tokens) - SPACE.action_start
    np.testing.assert_array_equal(got[0], expected_action_bins(np.arange(A.start, A.stop)))  # not bin 35, not text


def test_text_target_never_decodes_mask():
    tu = single_layout("tu", LAYOUT_CFG)

    def forward(params, tokens):
        return pattern_logits(tokens).at[..., SPACE.mask_id].set(99.0)
    r = make_decoder(Backbone(forward=forward, head=slicing_head), tu, SPACE, DecodeSettings(cache="none"),
                     num_bins=NUM_BINS)
    frames = RNG.integers(*SPACE.range(Modality.VISION), (1, 16))
    tokens = build_query(tu, {"frame0": frames, "frame1": frames}, SPACE, 1)
    out = np.asarray(r(None, tokens, jax.random.key(0)).spans["instruction"].tokens)
    assert (out == 5).all()   # the best text id that is not [MASK]


def test_temperature_sampling_stays_in_vocab_and_depends_on_key():
    w, u = dynamic_tables()
    settings = DecodeSettings(action=SpanSchedule("threshold", tau=0.9, block_len=7, temperature=1.0), cache="none")
    dec = make_decoder(dynamic_backbone(w, u), PO, SPACE, settings, num_bins=NUM_BINS)
    tokens = po_tokens(4)
    a = np.asarray(dec(None, tokens, jax.random.key(1)).spans["action"].tokens)
    b = np.asarray(dec(None, tokens, jax.random.key(2)).spans["action"].tokens)
    lo, hi = SPACE.action_range(NUM_BINS)
    assert ((a >= lo) & (a < hi)).all() and (a != b).any()


def test_bad_inputs():
    dec = make_decoder(Backbone(forward=lambda p, t: pattern_logits(t), head=slicing_head),
                       PO, SPACE, DecodeSettings(cache="none"), num_bins=NUM_BINS)
    with pytest.raises(ValueError, match=rf"tokens must be int32\[B, {PO.length}\]"):
        dec(None, np.zeros((2, 10), np.int32), jax.random.key(0))
    with pytest.raises(ValueError, match="cache='prefix' needs a Backbone"):
        make_decoder(Backbone(forward=None, head=slicing_head), PO, SPACE, DecodeSettings(cache="prefix"),
                     num_bins=NUM_BINS)
    with pytest.raises(ValueError, match="did you mean 'threshold'"):
        SpanSchedule("treshold")
    with pytest.raises(ValueError, match="did you mean 'bl7'"):
        DecodeSettings.preset("bl8")
    with pytest.raises(ValueError, match="tau"):
        SpanSchedule(tau=1.5)
