"""TFRecord framing (masked CRC32C), Example parsing and RLDS directory errors, without TensorFlow."""

import json
import os
import struct

import numpy as np
import pytest

from dynin_jax.data import example_proto
from dynin_jax.data.rlds import RLDSDataset, RLDSError, decode_codepoints, parse_features, sniff_image_format
from dynin_jax.data.tfrecord import (SkipReport, TFRecordError, crc32c, encode_record, iter_records, mask_crc,
                                     masked_crc32c, unmask_crc, write_records)


def _crc32c_reference(data: bytes) -> int:
    """Bitwise CRC-32C (reflected polynomial 0x82F63B78), independent of the crc32c package."""
    crc = 0xFFFFFFFF
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = (crc >> 1) ^ (0x82F63B78 if crc & 1 else 0)
    return crc ^ 0xFFFFFFFF


def _masked_reference(data: bytes) -> int:
    c = _crc32c_reference(data)
    return ((((c >> 15) | (c << 17)) & 0xFFFFFFFF) + 0xA282EAD8) & 0xFFFFFFFF


def test_crc32c_check_value_and_mask():
    assert crc32c(b"123456789") == 0xE3069283 == _crc32c_reference(b"123456789")
    for data in (b"", b"\x00" * 8, os.urandom(37)):
        assert masked_crc32c(data) == _masked_reference(data)
        assert unmask_crc(mask_crc(crc32c(data))) == crc32c(data)


def test_record_framing_matches_hand_layout():
    rec = encode_record(b"hello")
    length = struct.pack("<Q", 5)
    assert rec == length + struct.pack("<I", _masked_reference(length)) + b"hello" + struct.pack(
        "<I", _masked_reference(b"hello"))


@pytest.fixture
def records_file(tmp_path):
    payloads = [os.urandom(n) for n in (10, 0, 300, 7)]
    path = str(tmp_path / "x.tfrecord")
    write_records(path, payloads)
    return path, payloads


def test_round_trip_and_offsets(records_file):
    path, payloads = records_file
    got = list(iter_records(path))
    assert [d for _, d in got] == payloads
    offs = np.cumsum([0] + [len(p) + 16 for p in payloads[:-1]])
    assert [o for o, _ in got] == offs.tolist()


def _flip(path, offset):
    with open(path, "r+b") as f:
        f.seek(offset)
        b = f.read(1)
        f.seek(offset)
        f.write(bytes([b[0] ^ 0x40]))


def test_flipped_payload_byte_names_file_record_and_offset(records_file):
    path, payloads = records_file
    third = 16 + 10 + 16  # records 0 and 1 before it
    _flip(path, third + 12 + 5)
    with pytest.raises(TFRecordError) as e:
        list(iter_records(path))
    assert e.value.index == 2 and e.value.offset == third and path in str(e.value)
    assert "data CRC" in str(e.value)
    skip = SkipReport()
    got = [d for _, d in iter_records(path, skip=skip)]
    assert got == [payloads[0], payloads[1], payloads[3]] and skip.corrupt_records == 1


def test_flipped_length_byte_resynchronizes_when_skipping(records_file):
    path, payloads = records_file
    _flip(path, 16 + 10 + 1)  # length of record 1
    with pytest.raises(TFRecordError, match="length CRC"):
        list(iter_records(path))
    skip = SkipReport()
    got = [d for _, d in iter_records(path, skip=skip)]
    assert got == [payloads[0], payloads[2], payloads[3]] and skip.corrupt_records == 1


def test_truncated_file(records_file):
    path, payloads = records_file
    size = os.path.getsize(path)
    with open(path, "r+b") as f:
        f.truncate(size - 3)
    with pytest.raises(TFRecordError, match="truncated") as e:
        list(iter_records(path))
    assert e.value.index == 3 and e.value.offset == size - (7 + 16)
    skip = SkipReport()
    assert len(list(iter_records(path, skip=skip))) == 3 and skip.truncated_files == 1


def test_example_proto_wire_format():
    data = example_proto.make_example({"f": np.array([1.5, -2.0]), "i": np.array([3, -4]), "b": [b"ab"]})
    ex = example_proto.parse_example(data)
    vals = {k: example_proto.feature_value(v) for k, v in ex.features.feature.items()}
    np.testing.assert_array_equal(vals["f"], [1.5, -2.0])
    np.testing.assert_array_equal(vals["i"], [3, -4])
    assert vals["b"] == [b"ab"]
    # hand-encoded Example {features {feature {key: "k" value {int64_list {value: [1]}}}}}
    feature = b"\x1a\x03\x0a\x01\x01"           # Feature.int64_list (3) -> Int64List.value packed [1]
    entry = b"\x0a\x01k" + b"\x12" + bytes([len(feature)]) + feature
    features = b"\x0a" + bytes([len(entry)]) + entry
    hand = b"\x0a" + bytes([len(features)]) + features
    ex2 = example_proto.parse_example(hand)
    np.testing.assert_array_equal(example_proto.feature_value(ex2.features.feature["k"]), [1])


def test_features_tree_keeps_slashes_in_names():
    from dynin_jax.data.rlds_writer import episode_tree, image_leaf, tensor_leaf, text_leaf
    tree = episode_tree({"observation": {"image": image_leaf(4, 6, None),
                                         "clip_function_input/base_pose_tool_reached": tensor_leaf((7,), "float32",
                                                                                                   "zlib")},
                         "action": tensor_leaf((2,)), "is_first": tensor_leaf((), "bool"),
                         "language_instruction": text_leaf()}, {"file_path": text_leaf()})
    specs = parse_features(tree)
    assert set(specs) == {"steps/observation/image", "steps/observation/clip_function_input/base_pose_tool_reached",
                          "steps/action", "steps/is_first", "steps/language_instruction",
                          "episode_metadata/file_path"}
    s = specs["steps/observation/clip_function_input/base_pose_tool_reached"]
    assert (s.kind, s.shape, s.encoding) == ("tensor", (7,), "zlib")
    assert specs["steps/observation/image"].shape == (4, 6, 3) and specs["steps/is_first"].shape == ()


def test_missing_features_json_and_bad_version_dir(tmp_path):
    d = tmp_path / "ds" / "0.1.0"
    d.mkdir(parents=True)
    (d / "dataset_info.json").write_text(json.dumps({"name": "ds", "splits": [{"name": "train"}]}))
    with pytest.raises(RLDSError, match="features.json is missing"):
        RLDSDataset.open(str(tmp_path / "ds"))  # resolves the version directory first
    with pytest.raises(RLDSError, match="does not exist"):
        RLDSDataset.open(str(tmp_path / "nope"))


def test_magic_sniffing_and_codepoints():
    assert sniff_image_format(b"\xff\xd8\xff\xe0rest") == "jpeg"
    assert sniff_image_format(b"\x89PNG\r\n\x1a\n....") == "png"
    with pytest.raises(RLDSError, match="neither JPEG"):
        sniff_image_format(b"GIF89a..")
    codes = np.zeros(512, np.int32)
    codes[:5] = [ord(c) for c in "push "]
    assert decode_codepoints(codes) == "push "
