"""TokenSpace: the SPEC §2 layout, derived offsets, validation, serialization."""

import dataclasses

import pytest

from dynin_jax.tokens import CONTROL_NAMES, Modality, TokenSpace


def test_dynin_omni_layout_matches_spec_table():
    s = TokenSpace.dynin_omni()
    assert s.total == 139520 and s.total % 128 == 0
    assert s.range(Modality.TEXT) == (0, 126464)
    assert s.range(Modality.VISION) == (126464, 134656)
    assert s.range(Modality.SPEECH) == (134656, 138752)
    assert s.range(Modality.ACTION) == (138752, 139008)
    assert s.range(Modality.SENSOR) == (139008, 139264)
    assert s.range(Modality.SENSOR + 1) == (139264, 139520)
    assert (s.mask_id, s.bos_id, s.eos_id, s.pad_id, s.soi_id, s.eoi_id) == (
        126336, 126080, 126081, 126081, 126084, 126085)
    assert [s.control_id(n) for n in CONTROL_NAMES] == list(range(126110, 126119))
    assert s.action_range(32) == (138752, 138784)


def test_blocks_tile_the_space_without_overlap():
    for s in (TokenSpace.dynin_omni(), TokenSpace.tiny()):
        mods = [Modality.TEXT, Modality.VISION, Modality.SPEECH, Modality.ACTION] + [
            Modality.SENSOR + m for m in range(s.num_sensor_types)]
        ranges = [s.range(m) for m in mods]
        assert ranges[0][0] == 0 and ranges[-1][1] == s.total
        for (_, hi), (lo, _) in zip(ranges, ranges[1:]):
            assert hi == lo
        for m, (lo, hi) in zip(mods, ranges):
            assert s.modality_of(lo) == m and s.modality_of(hi - 1) == m
            assert s.slice(m) == slice(lo, hi)


def test_tiny_space_structure():
    s = TokenSpace.tiny()
    assert s.text_size >= 256 + 16 and s.vision_size == 256
    assert all(256 <= i < s.text_size for i in list(s.special_ids.values()) + list(s.control_ids.values()))


@pytest.mark.parametrize("change, match", [
    (dict(mask_id=126080), "overlap"),
    (dict(control_start=126464 - 3), "inside the text block"),
    (dict(control_start=126333), "overlap"),
    (dict(vision_size=0), "vision_size"),
    (dict(speech_size=-1), "speech_size"),
    (dict(sensor_block_sizes=(256, 0)), r"sensor_block_sizes\[1\]"),
    (dict(pad_id=126084), "pad_id"),
])
def test_validation_errors_name_the_field(change, match):
    base = dataclasses.asdict(TokenSpace.dynin_omni())
    with pytest.raises(ValueError, match=match):
        TokenSpace(**{**base, **change})


def test_lookup_errors():
    s = TokenSpace.tiny()
    with pytest.raises(ValueError, match="unknown control token"):
        s.control_id("pick")
    with pytest.raises(ValueError, match="num_bins"):
        s.action_range(s.action_size + 1)
    with pytest.raises(ValueError, match="outside the token space"):
        s.modality_of(s.total)
    with pytest.raises(ValueError, match="unknown modality"):
        s.range(Modality.SENSOR + 5)
    with pytest.raises(ValueError, match="unknown token space"):
        TokenSpace.by_name("huge")


def test_json_round_trip_and_bad_keys():
    s = TokenSpace.dynin_omni(action_size=128, sensor_block_sizes=(64,))
    assert TokenSpace.from_json(s.to_json()) == s
    d = s.to_dict()
    d["extra"] = 1
    with pytest.raises(ValueError, match="unknown keys"):
        TokenSpace.from_dict(d)
