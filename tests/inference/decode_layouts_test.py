"""Decode layouts: query assembly equals training serialization; the joint composite layout; errors."""

import numpy as np
import pytest

from dynin_jax.inference import build_query, joint_layout, single_layout
from dynin_jax.inference.layouts import instruction_span, metadata_span
from dynin_jax.objectives import LayoutConfig, make_layout, serialize
from dynin_jax.tokens import Modality

from inference_fakes import SPACE

RNG = np.random.default_rng(0)
CFG = LayoutConfig(image_tokens=16, instruction_len=12, action_len=35, metadata_len=8, po_goal=True,
                   sensor_lens=(5,), tu_frames=2)


def example():
    vis = SPACE.range(Modality.VISION)
    return {"image": RNG.integers(*vis, 16), "instruction": np.array([72, 105, 33]),
            "actions": RNG.integers(SPACE.action_start, SPACE.action_start + 32, 35),
            "next_image": RNG.integers(*vis, 16), "goal_image": RNG.integers(*vis, 16),
            "frames": RNG.integers(*vis, (2, 16)), "metadata": np.array([77, 78]),
            "sensor0": RNG.integers(*SPACE.range(Modality.SENSOR), 5)}


@pytest.mark.parametrize("objective", ["po", "wm", "gp", "tu"])
def test_build_query_equals_serialize(objective):
    ex = example()
    want = serialize(objective, ex, make_layout(objective, CFG), SPACE).tokens
    layout = single_layout(objective, CFG)
    parts = {"image": ex["image"], "instruction": instruction_span([ex["instruction"]], 12, SPACE)[0],
             "metadata": metadata_span([ex["metadata"]], 7, SPACE)[0], "goal_image": ex["goal_image"],
             "next_image": ex["next_image"], "action": ex["actions"], "sensor0": ex["sensor0"],
             "frame0": ex["frames"][0], "frame1": ex["frames"][1]}
    if objective == "tu":
        parts["instruction"] = want[layout.span("instruction").slice]
    got = build_query(layout, parts, SPACE, 3)
    np.testing.assert_array_equal(got, np.tile(want, (3, 1)))
    t = layout.targets[0]
    masked = build_query(layout, {k: v for k, v in parts.items() if k != t.name}, SPACE, 1)[0]
    assert (masked[t.slice] == SPACE.mask_id).all()
    np.testing.assert_array_equal(np.delete(masked, np.arange(t.start, t.stop)), np.delete(want, np.arange(t.start, t.stop)))


@pytest.mark.parametrize("goal", [False, True])
def test_joint_layout(goal):
    j = joint_layout(CFG, goal=goal)
    po, wm = make_layout("po", CFG), make_layout("wm", CFG)
    assert [s.name for s in j.targets] == ["action", "next_image"]
    assert [s.modality for s in j.targets] == [Modality.ACTION, Modality.VISION]
    assert (j.spans[0].token, j.spans[1].token) == ("po", "wm")
    assert j.has_span("goal_image") is goal and j.has_span("metadata") and j.has_span("sensor0")
    assert j.span("next_image").start == j.span("action").stop + 2   # eoact, soi
    extra = 1 + 18 + (0 if goal else -18)                             # the wm marker and the next-state image
    assert j.length == po.length + extra
    assert j.length == wm.length + 1 + 8 + (18 if goal else 0) + 7    # po marker, metadata, goal, sensor
    np.testing.assert_array_equal(j.target_positions(), np.r_[j.span("action").slice.start:j.span("action").stop,
                                                              j.span("next_image").start:j.span("next_image").stop])
    act, ctx = j.active_positions(2), j.context_positions(2)
    assert np.union1d(act, ctx).size == j.length and np.intersect1d(act, ctx).size == 0
    # the window reaches two positions past the next-state span, clipped where it ends the sequence (no goal)
    assert j.span("action").start - 2 in act and min(j.span("next_image").stop + 1, j.length - 1) in act


def test_query_errors():
    layout = single_layout("po", CFG)
    good = {"image": RNG.integers(*SPACE.range(Modality.VISION), 16),
            "instruction": instruction_span([[72]], 12, SPACE)[0],
            "metadata": metadata_span([[77]], 7, SPACE)[0], "goal_image": RNG.integers(*SPACE.range(Modality.VISION), 16),
            "sensor0": RNG.integers(*SPACE.range(Modality.SENSOR), 5)}
    build_query(layout, good, SPACE, 2)
    with pytest.raises(ValueError, match="missing span 'goal_image'"):
        build_query(layout, {k: v for k, v in good.items() if k != "goal_image"}, SPACE, 2)
    with pytest.raises(ValueError, match=r"span 'image' has shape \(2, 9\), expected \(2, 16\)"):
        build_query(layout, {**good, "image": np.zeros((2, 9), np.int32)}, SPACE, 2)
    with pytest.raises(ValueError, match="outside its block"):
        build_query(layout, {**good, "image": np.zeros(16, np.int32)}, SPACE, 2)
    with pytest.raises(ValueError, match="longer|> instruction_len"):
        instruction_span([list(range(65, 80))], 12, SPACE)
    with pytest.raises(ValueError, match="metadata 0"):
        metadata_span([list(range(65, 80))], 7, SPACE)
