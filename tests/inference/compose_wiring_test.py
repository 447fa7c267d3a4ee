"""The six compositions wired through a fake backbone that records every token batch it is shown."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dynin_jax.inference import DecodeSettings
from dynin_jax.inference.compose import COMPOSITIONS, Composer, QueryInputs, composition_spec
from dynin_jax.inference.layouts import instruction_span, joint_layout, single_layout
from dynin_jax.inference.rerank import RerankSettings
from dynin_jax.tokens import Modality

from inference_fakes import (LAYOUT_CFG, NUM_BINS, SPACE, RecordingBackbone, expected_action_bins,
                             expected_vision_ids, pattern_logits)

RNG = np.random.default_rng(0)
B = 2
PO = single_layout("po", LAYOUT_CFG)
WM = single_layout("wm", LAYOUT_CFG)
GP = single_layout("gp", LAYOUT_CFG)
PO_ACTION = PO.span("action")
SECOND_BEST = (3 * np.arange(PO_ACTION.start, PO_ACTION.stop) + 1) % NUM_BINS   # runner-up bins of the Policy
ID = {n: SPACE.control_id(n) for n in ("po", "wm", "gp")}


def wm_bonus(tokens):
    """World Modeling rows get a sharper next-state prediction the more runner-up bins they hold."""
    if tokens.shape[1] != WM.length:
        return jnp.full(tokens.shape[:1], 5.0)
    acts = tokens[:, WM.span("action").slice] - SPACE.action_start
    n = jnp.sum(acts == jnp.asarray(SECOND_BEST), axis=1)
    return jnp.where(tokens[:, 0] == ID["wm"], 1.0 + 2.0 * n, 5.0)


def inputs():
    return QueryInputs(image=RNG.integers(*SPACE.range(Modality.VISION), (B, 16)).astype(np.int32),
                       instruction=instruction_span([[65, 66], [67]], LAYOUT_CFG.instruction_len, SPACE))


FAKE = RecordingBackbone(lambda t: pattern_logits(t, wm_bonus=wm_bonus))
# one set of compiled decoders shared by every test (compositions differ only in how they chain them)
BASE = Composer(FAKE.backbone, SPACE, LAYOUT_CFG, num_bins=NUM_BINS, decode=DecodeSettings.preset("bl7", cache="none"))


def run(name, rerank=None):
    FAKE.calls.clear()
    comp = BASE.with_settings(composition=name, rerank=rerank)
    x = inputs()
    return FAKE, x, comp(None, x, jax.random.key(0))


def first_call(fake, marker, batch=B):
    calls = [c for c in fake.calls_starting_with(ID[marker]) if c.shape[0] == batch]
    assert calls, f"no {marker} query of batch {batch} was run"
    return calls[0]


def test_action_only():
    fake, x, out = run("action_only")
    po = first_call(fake, "po")
    assert po.shape[1] == PO.length
    np.testing.assert_array_equal(po[:, PO.span("image").slice], x.image)
    assert (po[:, PO_ACTION.slice] == SPACE.mask_id).all()
    assert not fake.calls_starting_with(ID["gp"]) and not fake.calls_starting_with(ID["wm"])
    np.testing.assert_array_equal(out.action_tokens - SPACE.action_start,
                                  np.tile(expected_action_bins(np.arange(PO_ACTION.start, PO_ACTION.stop)), (B, 1)))
    assert out.goal_image is None and out.next_image is None and out.rerank is None
    assert set(out.evals) == {"po"} and (out.evals["po"] == 35).all()


def test_goal_guided_shows_the_predicted_goal_to_the_policy():
    fake, x, out = run("goal_guided")
    gp = first_call(fake, "gp")
    np.testing.assert_array_equal(gp[:, GP.span("image").slice], x.image)   # x_0 = the current frame by default
    g = GP.span("goal_image")
    np.testing.assert_array_equal(out.goal_image, np.tile(expected_vision_ids(np.arange(g.start, g.stop)), (B, 1)))
    po_goal = single_layout("po", LAYOUT_CFG, po_goal=True)
    calls = [c for c in fake.calls_starting_with(ID["po"]) if c.shape[1] == po_goal.length]
    assert calls
    for c in calls:  # every Policy evaluation sees the goal
        np.testing.assert_array_equal(c[:, po_goal.span("goal_image").slice], out.goal_image)
    assert set(out.evals) == {"gp", "po_goal"}


def test_goal_given_skips_goal_prediction():
    fake = RecordingBackbone()
    comp = Composer(fake.backbone, SPACE, LAYOUT_CFG, num_bins=NUM_BINS, decode=DecodeSettings(cache="none"))
    goal = RNG.integers(*SPACE.range(Modality.VISION), (B, 16)).astype(np.int32)
    out = comp(None, QueryInputs(**{**inputs().__dict__, "goal_image": goal}), jax.random.key(0))
    assert not fake.calls_starting_with(ID["gp"])
    np.testing.assert_array_equal(out.goal_image, goal)


@pytest.mark.parametrize("name,goal", [("joint", False), ("goal_guided_joint", True)])
def test_joint_restricts_each_span_to_its_vocabulary(name, goal):
    fake, x, out = run(name)
    layout = joint_layout(LAYOUT_CFG, goal=goal)
    calls = [c for c in fake.calls_starting_with(ID["po"]) if c.shape[1] == layout.length]
    assert calls
    first = calls[0]
    assert first[0, 1] == ID["wm"]                                      # both objective markers
    assert (first[:, layout.span("action").slice] == SPACE.mask_id).all()
    assert (first[:, layout.span("next_image").slice] == SPACE.mask_id).all()
    a, v = layout.span("action"), layout.span("next_image")
    np.testing.assert_array_equal(out.action_tokens - SPACE.action_start,
                                  np.tile(expected_action_bins(np.arange(a.start, a.stop)), (B, 1)))
    np.testing.assert_array_equal(out.next_image, np.tile(expected_vision_ids(np.arange(v.start, v.stop)), (B, 1)))
    if goal:
        for c in calls:
            np.testing.assert_array_equal(c[:, layout.span("goal_image").slice], out.goal_image)
    else:
        assert not fake.calls_starting_with(ID["gp"])


def runner_up_chunk():
    """c0 with the four lowest-confidence (here: the first four, all tie) positions at their runner-up bin."""
    c0 = expected_action_bins(np.arange(PO_ACTION.start, PO_ACTION.stop))
    c = c0.copy()
    c[:4] = SECOND_BEST[:4]
    return c0, c


def test_wm_filter_accepts_when_both_conditions_hold():
    fake, x, out = run("wm_filter", rerank=RerankSettings(num_positions=4, top_k=2, alpha_prior=0.0, delta=0.0))
    c0, best = runner_up_chunk()
    wm_decode = first_call(fake, "wm")                                   # y predicted once from c0
    np.testing.assert_array_equal(wm_decode[:, WM.span("action").slice] - SPACE.action_start, np.tile(c0, (B, 1)))
    s = RerankSettings(num_positions=4, top_k=2)
    scoring = first_call(fake, "wm", batch=B * (1 + s.num_candidates()))
    rows = scoring.reshape(B, 1 + s.num_candidates(), -1)[..., WM.span("action").slice] - SPACE.action_start
    np.testing.assert_array_equal(rows[:, 0], np.tile(c0, (B, 1)))    # c0 scored with the candidates
    np.testing.assert_array_equal(rows[:, 1:], np.asarray(out.rerank.candidates))
    assert (scoring[:, WM.span("next_image").slice] == SPACE.mask_id).all()
    assert np.asarray(out.rerank.accepted).all()
    np.testing.assert_array_equal(out.action_tokens - SPACE.action_start, np.tile(best, (B, 1)))
    y = WM.span("next_image")
    np.testing.assert_array_equal(out.next_image, np.tile(expected_vision_ids(np.arange(y.start, y.stop)), (B, 1)))


@pytest.mark.parametrize("rerank", [RerankSettings(alpha_prior=0.0, delta=100.0),   # WM margin fails
                                    RerankSettings(alpha_prior=500.0, delta=0.0)])   # ranking score fails
def test_wm_filter_keeps_the_base_output_when_the_gate_fails(rerank):
    _, _, out = run("wm_filter", rerank=rerank)
    c0, _ = runner_up_chunk()
    assert not np.asarray(out.rerank.accepted).any()
    np.testing.assert_array_equal(out.action_tokens - SPACE.action_start, np.tile(c0, (B, 1)))


def test_goal_guided_wm_filter_scores_against_the_goal():
    s = RerankSettings(alpha_prior=0.0, delta=0.0)
    fake, x, out = run("goal_guided_wm_filter", rerank=s)
    assert set(out.evals) == {"gp", "po_goal", "rerank"}                  # no next-state query
    # E_WM(c0) recomputed in numpy with the goal as the reference
    y_span = WM.span("next_image")
    c0, _ = runner_up_chunk()
    vis = np.zeros(SPACE.vision_size)
    sharp = 1.0 + 2.0 * np.sum(c0 == SECOND_BEST)
    want = []
    for j, p in enumerate(range(y_span.start, y_span.stop)):
        lg = vis.copy()
        lg[(7 * p) % 256] = sharp
        logp = lg - np.log(np.exp(lg).sum())
        want.append(-logp[out.goal_image[0, j] - SPACE.vision_start])
    np.testing.assert_allclose(np.asarray(out.rerank.e_wm)[0, 0], np.mean(want), rtol=1e-5)


def test_every_composition_runs_and_unknown_names_fail():
    assert sorted(COMPOSITIONS) == sorted(["action_only", "joint", "goal_guided", "wm_filter", "goal_guided_joint",
                                           "goal_guided_wm_filter"])
    with pytest.raises(ValueError, match="did you mean 'goal_guided'"):
        composition_spec("goal_guidd")
    with pytest.raises(ValueError, match="unknown inference composition"):
        Composer(RecordingBackbone().backbone, SPACE, LAYOUT_CFG, num_bins=NUM_BINS, composition="beam")
