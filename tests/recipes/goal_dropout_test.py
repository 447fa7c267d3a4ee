"""objectives.po_goal_dropout (train/data_feed.GoalDropoutFeed): a PO example with its goal span masked
out of attention is what the goal-free PO layout shows, so one checkpoint serves compositions (a) and (c)."""

import dataclasses

import jax
import numpy as np
import pytest

from dynin_jax import model as model_lib
from dynin_jax.objectives import LayoutConfig, Objective, make_layouts
from dynin_jax.tokens import TokenSpace
from dynin_jax.train.data_feed import GoalDropoutFeed


class _Feed:
    def __init__(self, layouts, batch=64):
        self.layouts, self.b = layouts, batch
        self.action_stats = {"x": 1}

    def batch(self, objective, micro_step, request):
        L = self.layouts[Objective.parse(objective)].length
        return {"tokens": np.zeros((self.b, L), np.int32), "attn_mask": np.ones((self.b, L), bool)}


def test_dropout_masks_the_goal_suffix_of_a_fraction_of_po_rows():
    cfg = LayoutConfig(image_tokens=4, instruction_len=6, action_len=35, po_goal=True)
    layouts = make_layouts(cfg)
    po = layouts[Objective.PO]
    feed = GoalDropoutFeed(_Feed(layouts), po, 0.25, seed=0)
    start = po.span("goal_image_soi").start
    rates = []
    for n in range(20):
        m = feed.batch("po", n, 0)["attn_mask"]
        dropped = ~m[:, start:].any(1)
        assert np.all(m[:, :start]) and np.all(m[~dropped, start:])  # only whole goal suffixes
        rates.append(dropped.mean())
        np.testing.assert_array_equal(m, feed.batch("po", n, 0)["attn_mask"])  # pure function of (n, r)
    assert 0.15 < np.mean(rates) < 0.35
    assert feed.batch("wm", 0, 1)["attn_mask"].all() and feed.action_stats == {"x": 1}
    with pytest.raises(ValueError, match="po_goal"):
        GoalDropoutFeed(_Feed(layouts), make_layouts(dataclasses.replace(cfg, po_goal=False))[Objective.PO], 0.2, 0)
    # sensor windows come before the action span: the goal is still the suffix, and only it is hidden
    with_sensor = make_layouts(dataclasses.replace(cfg, sensor_lens=(3,)))
    po_s = with_sensor[Objective.PO]
    assert po_s.names[-3:] == ("goal_image_soi", "goal_image", "goal_image_eoi")
    m = GoalDropoutFeed(_Feed(with_sensor), po_s, 0.9, 0).batch("po", 0, 0)["attn_mask"]
    assert m[:, po_s.span("sensor0").slice].all() and not m[:, po_s.span("goal_image").slice].all()


def test_masked_goal_equals_the_goal_free_layout():
    space = TokenSpace.tiny()
    mcfg = model_lib.ModelConfig.preset("tiny", space.total, attention_impl="xla")
    graphdef, params = model_lib.init(mcfg, jax.random.key(0))
    cfg = LayoutConfig(image_tokens=4, instruction_len=6, action_len=7, po_goal=True)
    with_goal = make_layouts(cfg)[Objective.PO]
    without = make_layouts(dataclasses.replace(cfg, po_goal=False))[Objective.PO]
    start = with_goal.span("goal_image_soi").start
    assert start == without.length
    tokens = np.asarray(jax.random.randint(jax.random.key(1), (2, with_goal.length), 0, 256), np.int32)
    mask = np.ones(tokens.shape, bool)
    mask[:, start:] = False
    h_masked = model_lib.apply(graphdef, params, tokens, mask, return_logits=False, return_hidden=True)
    h_short = model_lib.apply(graphdef, params, tokens[:, :start], None, return_logits=False, return_hidden=True)
    h_masked = h_masked[1] if isinstance(h_masked, tuple) else h_masked
    h_short = h_short[1] if isinstance(h_short, tuple) else h_short
    np.testing.assert_allclose(np.asarray(h_masked)[:, :start], np.asarray(h_short), atol=1e-5)
