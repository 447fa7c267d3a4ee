"""serialize / collate: hand-checked token layouts on the tiny space and input validation."""

import numpy as np
import pytest

from dynin_jax.objectives import LayoutConfig, Objective, collate, make_layouts, serialize
from dynin_jax.tokens import TokenSpace

SPACE = TokenSpace.tiny()
# tiny ids: BOS 256 EOS 257 SOI 258 EOI 259; <|po|> 264 wm 265 tu 266 gp 267 soact 268 eoact 269
# sosen 270 eosen 271 meta 272; vision 384.., action 672.., sensor0 736..
CFG = LayoutConfig(image_tokens=2, instruction_len=5, action_len=3, tu_frames=2, metadata_len=3,
                   po_goal=True, sensor_lens=(2,))
LAYOUTS = make_layouts(CFG)


def example(**over):
    ex = {
        "image": np.array([400, 401]), "instruction": np.array([10, 11]), "metadata": np.array([50]),
        "actions": np.array([672, 673, 700]), "action_norm": np.array([-1.0, 0.0, 0.5], np.float32),
        "goal_image": np.array([500, 501]), "next_image": np.array([600, 601]),
        "frames": np.array([[400, 401], [410, 411]]), "sensor0": np.array([740, 741]),
    }
    ex.update(over)
    return ex


EXPECTED = {
    Objective.PO: ([264, 258, 400, 401, 259, 256, 10, 11, 257, 257, 272, 50, 257, 270, 740, 741, 271,
                    268, 672, 673, 700, 269, 258, 500, 501, 259],
                   [0, 0, 1, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 4, 4, 0, 0, 3, 3, 3, 0, 0, 1, 1, 0], (18, 21)),
    Objective.WM: ([265, 258, 400, 401, 259, 256, 10, 11, 257, 257, 268, 672, 673, 700, 269, 258, 600, 601, 259],
                   [0, 0, 1, 1, 0, 0, 0, 0, 0, 0, 0, 3, 3, 3, 0, 0, 1, 1, 0], (16, 18)),
    Objective.GP: ([267, 258, 400, 401, 259, 256, 10, 11, 257, 257, 258, 500, 501, 259],
                   [0, 0, 1, 1, 0, 0, 0, 0, 0, 0, 0, 1, 1, 0], (11, 13)),
    Objective.TU: ([266, 258, 400, 401, 259, 258, 410, 411, 259, 256, 10, 11, 257, 257],
                   [0, 0, 1, 1, 0, 0, 1, 1, 0, 0, 0, 0, 0, 0], (10, 14)),
}


@pytest.mark.parametrize("objective", list(Objective))
def test_hand_checked_layout(objective):
    tokens, modality, (t0, t1) = EXPECTED[objective]
    s = serialize(objective, example(), LAYOUTS[objective], SPACE)
    assert s.tokens.dtype == np.int32 and s.tokens.tolist() == tokens
    assert s.modality.tolist() == modality
    assert np.flatnonzero(s.target_mask).tolist() == list(range(t0, t1))
    assert LAYOUTS[objective].target_slice == slice(t0, t1)
    assert s.attn_mask.all() and s.attn_mask.shape == (len(tokens),)
    if objective is Objective.PO:
        np.testing.assert_array_equal(s.action_norm, [-1.0, 0.0, 0.5])
    else:
        assert s.action_norm is None


def test_instruction_fills_span_exactly():
    full = np.array([10, 11, 12])  # 3 + BOS + EOS = instruction_len 5
    po = serialize("po", example(instruction=full), LAYOUTS[Objective.PO], SPACE)
    assert po.tokens[5:10].tolist() == [256, 10, 11, 12, 257]
    tu = serialize("TU", example(instruction=full), LAYOUTS[Objective.TU], SPACE)
    assert tu.tokens[9:].tolist() == [256, 10, 11, 12, 257]


def test_po_without_action_norm_and_collate():
    lay = LAYOUTS[Objective.PO]
    ex = example()
    del ex["action_norm"]
    a = serialize("po", ex, lay, SPACE)
    b = serialize("po", example(action_norm=np.array([0.25, 0.5, 1.0])), lay, SPACE)
    assert a.action_norm is None
    batch = collate([a, b])
    assert batch["tokens"].shape == (2, lay.length) and batch["tokens"].dtype == np.int32
    assert batch["target_mask"].shape == batch["attn_mask"].shape == batch["modality"].shape == (2, lay.length)
    np.testing.assert_array_equal(batch["action_norm"], [[0, 0, 0], [0.25, 0.5, 1.0]])
    assert batch["action_norm_valid"].tolist() == [False, True]


def test_collate_non_po_and_mixed_layouts():
    wm = serialize("wm", example(), LAYOUTS[Objective.WM], SPACE)
    assert collate([wm, wm])["action_norm"].shape == (2, 0)
    assert collate([wm], action_len=3)["action_norm"].shape == (1, 3)
    gp = serialize("gp", example(), LAYOUTS[Objective.GP], SPACE)
    tu = serialize("tu", example(), LAYOUTS[Objective.TU], SPACE)
    assert gp.tokens.shape == tu.tokens.shape  # same length, different target span
    with pytest.raises(ValueError, match="target span"):
        collate([gp, tu])
    with pytest.raises(ValueError, match="length"):
        collate([gp, wm])
    with pytest.raises(ValueError, match="no items"):
        collate([])


def test_extra_keys_ignored_and_num_bins():
    lay = LAYOUTS[Objective.GP]
    s = serialize("gp", example(actions=np.array([1, 2, 3]), unrelated=np.zeros(3)), lay, SPACE)
    assert s.tokens.tolist() == EXPECTED[Objective.GP][0]
    serialize("po", example(actions=np.array([672, 673, 687])), LAYOUTS[Objective.PO], SPACE, num_bins=16)


BAD = [
    ("po", dict(instruction=np.array([], np.int64)), "instruction is empty"),
    ("tu", dict(instruction=np.array([], np.int64)), "instruction is empty"),
    ("po", dict(instruction=np.arange(10, 14)), r"instruction: 4 tokens \+ BOS/EOS > instruction_len 5"),
    ("tu", dict(instruction=np.arange(10, 14)), r"instruction: 4 tokens \+ BOS/EOS > instruction_len 5"),
    ("po", dict(instruction=np.array([10, 257])), r"instruction: .*reserved id 257"),
    ("po", dict(instruction=np.array([10, 265])), r"instruction: .*<\|wm\|>"),
    ("po", dict(image=np.array([400])), "image has 1 tokens, layout expects 2"),
    ("wm", dict(next_image=np.array([600, 601, 602])), "next_image has 3 tokens, layout expects 2"),
    ("gp", dict(goal_image=np.array([500, 10])), r"goal_image: id 10 at position 1 is outside the vision"),
    ("po", dict(image=np.array([400.0, 401.0])), "image must hold integer"),
    ("po", dict(actions=np.array([672, 10, 673])), r"actions: id 10 at position 1 is outside the action block"),
    ("wm", dict(actions=np.array([672, 673, 736])), r"actions: id 736 .*action block \[672, 736\)"),
    ("po", dict(action_norm=np.array([0.1, np.nan, 0.2])), "action_norm holds NaN"),
    ("po", dict(action_norm=np.array([0.1, 0.2])), "action_norm has 2 values, layout expects 3"),
    ("po", dict(action_norm=np.array([0.1, 1.5, 0.2])), r"action_norm must lie in \[-1, 1\]"),
    ("tu", dict(frames=np.array([[400, 401]])), r"frames has shape \(1, 2\), layout expects \(2, 2\)"),
    ("tu", dict(frames=np.array([[400, 401], [410, 5]])), r"frames\[1\]: id 5"),
    ("po", dict(sensor0=np.array([740, 780])), r"sensor0: id 780 .*\[736, 768\)"),
    ("po", dict(metadata=np.array([50, 51, 52])), r"metadata: 3 tokens > metadata_len - 1 = 2"),
    ("po", dict(metadata=np.array([], np.int64)), "metadata is empty"),
]


@pytest.mark.parametrize("objective,over,match", BAD)
def test_bad_input(objective, over, match):
    with pytest.raises(ValueError, match=match):
        serialize(objective, example(**over), LAYOUTS[Objective.parse(objective)], SPACE)


@pytest.mark.parametrize("objective,key", [("po", "goal_image"), ("po", "sensor0"), ("po", "metadata"),
                                           ("po", "actions"), ("wm", "next_image"), ("gp", "instruction"),
                                           ("tu", "frames")])
def test_missing_key(objective, key):
    ex = example()
    del ex[key]
    with pytest.raises(ValueError, match=f"missing '{key}'"):
        serialize(objective, ex, LAYOUTS[Objective.parse(objective)], SPACE)


def test_bad_objective_and_mismatch():
    with pytest.raises(ValueError, match="unknown objective 'xx'"):
        serialize("xx", example(), LAYOUTS[Objective.PO], SPACE)
    with pytest.raises(ValueError, match="layout is for po"):
        serialize("wm", example(), LAYOUTS[Objective.PO], SPACE)
    with pytest.raises(ValueError, match="active action"):
        serialize("po", example(), LAYOUTS[Objective.PO], SPACE, num_bins=16)  # id 700 = bin 28


def test_sensor_type_missing_from_space():
    space = TokenSpace.tiny(sensor_block_sizes=())
    with pytest.raises(ValueError, match="sensor0: the layout has sensor type 0"):
        serialize("po", example(), LAYOUTS[Objective.PO], space)
