"""Layouts: contiguous spans covering [0, L), one target of the right modality, span names."""

import dataclasses

import pytest

from dynin_jax.objectives import LayoutConfig, Objective, make_layout, make_layouts
from dynin_jax.tokens import Modality

CONFIGS = [
    LayoutConfig(image_tokens=4, instruction_len=6, action_len=7),
    LayoutConfig(image_tokens=16, instruction_len=12, action_len=35, tu_frames=3, metadata_len=9,
                 po_goal=True, sensor_lens=(5, 3)),
]
TARGET_MODALITY = {Objective.PO: Modality.ACTION, Objective.WM: Modality.VISION,
                   Objective.GP: Modality.VISION, Objective.TU: Modality.TEXT}


@pytest.mark.parametrize("cfg", CONFIGS)
def test_spans_contiguous_cover_and_one_target(cfg):
    layouts = make_layouts(cfg)
    assert list(layouts) == [Objective.PO, Objective.WM, Objective.GP, Objective.TU]
    for o, lay in layouts.items():
        covered = []
        for s in lay.spans:
            covered.extend(range(s.start, s.start + s.length))
        assert covered == list(range(lay.length)), o
        targets = [s for s in lay.spans if s.role == "target"]
        assert len(targets) == 1 and targets[0] == lay.target
        assert lay.target.modality == TARGET_MODALITY[o]
        assert lay.target_slice == slice(lay.target.start, lay.target.start + lay.target.length)
        assert lay.spans[0].name == "objective" and lay.spans[0].token == o.value
        for s in lay.spans:
            assert (s.role == "fixed") == (s.length == 1 and s.token is not None)


@pytest.mark.parametrize("cfg", CONFIGS)
def test_target_lengths_and_total_lengths(cfg):
    L = make_layouts(cfg)
    n_img, n_ins, n_act = cfg.image_tokens, cfg.instruction_len, cfg.action_len
    assert L[Objective.PO].target.length == n_act and L[Objective.PO].target.name == "action"
    assert L[Objective.WM].target.name == "next_image" and L[Objective.WM].target.length == n_img
    assert L[Objective.GP].target.name == "goal_image" and L[Objective.GP].target.length == n_img
    assert L[Objective.TU].target.name == "instruction" and L[Objective.TU].target.length == n_ins - 1
    po_extra = cfg.metadata_len + (n_img + 2 if cfg.po_goal else 0) + sum(n + 2 for n in cfg.sensor_lens)
    assert L[Objective.PO].length == 1 + (n_img + 2) + n_ins + (n_act + 2) + po_extra
    assert L[Objective.WM].length == 1 + (n_img + 2) + n_ins + (n_act + 2) + (n_img + 2)
    assert L[Objective.GP].length == 1 + (n_img + 2) + n_ins + (n_img + 2)
    assert L[Objective.TU].length == 1 + cfg.tu_frames * (n_img + 2) + n_ins


def test_po_span_order_with_all_options():
    lay = make_layout("po", CONFIGS[1])
    assert lay.names == (
        "objective", "image_soi", "image", "image_eoi", "instruction", "metadata_meta", "metadata",
        "sensor0_sosen", "sensor0", "sensor0_eosen", "sensor1_sosen", "sensor1", "sensor1_eosen",
        "action_soact", "action", "action_eoact", "goal_image_soi", "goal_image", "goal_image_eoi")
    assert lay.span("metadata").length == 8  # metadata_len counts <|meta|>
    assert lay.span("sensor1").modality == Modality.SENSOR + 1
    assert lay.span("sensor0").role == "context" and lay.span("goal_image").role == "context"


def test_wm_action_is_visible_context():
    lay = make_layout(Objective.WM, CONFIGS[0])
    assert lay.span("action").role == "context" and lay.span("action").modality == Modality.ACTION


def test_span_lookup_error_lists_names():
    lay = make_layout("gp", CONFIGS[0])
    with pytest.raises(ValueError, match=r"no span 'action'.*goal_image"):
        lay.span("action")


def test_objective_parse():
    assert Objective.parse("PO") is Objective.PO
    assert Objective.parse("wm") is Objective.WM
    assert Objective.parse(Objective.TU) is Objective.TU
    assert str(Objective.GP) == "gp"
    with pytest.raises(ValueError, match=r"^unknown objective 'xx'; expected one of po, wm, gp, tu$"):
        Objective.parse("xx")
    with pytest.raises(ValueError, match="unknown objective"):
        make_layout("policy", CONFIGS[0])


@pytest.mark.parametrize("field,value", [("image_tokens", 0), ("instruction_len", 2), ("action_len", 0),
                                         ("tu_frames", 0), ("metadata_len", 1), ("sensor_lens", (4, 0))])
def test_layout_config_validation(field, value):
    with pytest.raises(ValueError, match=field):
        dataclasses.replace(CONFIGS[0], **{field: value})


def test_layouts_are_hashable_static_args():
    a, b = make_layout("po", CONFIGS[1]), make_layout("po", CONFIGS[1])
    assert a == b and hash(a) == hash(b)
    assert make_layout("po", CONFIGS[0]) != a
