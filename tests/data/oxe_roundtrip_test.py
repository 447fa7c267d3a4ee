"""RLDS written here by hand (Example message + masked CRC32C) -> convert -> MCAP -> samples equal the
original arrays; the generated multi-source set goes through the same path; shard verification."""

import io
import json
import os
import struct

import numpy as np
import pytest
from PIL import Image

from dynin_jax.data import example_proto
from dynin_jax.data.convert import convert_source
from dynin_jax.data.mcap_shards import ShardError, ShardReader, verify_shard
from dynin_jax.data.pipeline import build_pipeline
from dynin_jax.data.rlds import RLDSDataset
from dynin_jax.data.stats import load_stats, source_stats
from dynin_jax.data.synthetic_oxe import SYNTHETIC_SOURCES, write_synthetic_oxe
from dynin_jax.tokenizers.action import normalize_with_stats, tokenize_with_stats
from dynin_jax.tokenizers.text import ByteTokenizer
from dynin_jax.tokenizers.vision import ColorGridTokenizer
from dynin_jax.tokens import TokenSpace
import crc32c

SOURCE = "stanford_hydra_dataset_converted_externally_to_rlds"  # a[:6], INV(a[6]), PNG image + wrist


def _masked(data: bytes) -> int:
    c = crc32c.crc32c(data)
    return ((((c >> 15) | (c << 17)) & 0xFFFFFFFF) + 0xA282EAD8) & 0xFFFFFFFF


def _png(img):
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    return buf.getvalue()


def _leaf(kind, **kw):
    if kind == "image":
        return {"pythonClassName": "tensorflow_datasets.core.features.image_feature.Image",
                "image": {"shape": {"dimensions": ["16", "16", "3"]}, "dtype": "uint8", "encodingFormat": "png"}}
    if kind == "text":
        return {"pythonClassName": "tensorflow_datasets.core.features.text_feature.Text", "text": {}}
    dims = kw.get("shape", [])
    return {"pythonClassName": "tensorflow_datasets.core.features.tensor_feature.Tensor",
            "tensor": {"shape": {"dimensions": [str(d) for d in dims]} if dims else {}, "dtype": kw["dtype"],
                       "encoding": "none"}}


def _fd(children):
    return {"pythonClassName": "tensorflow_datasets.core.features.features_dict.FeaturesDict",
            "featuresDict": {"features": children}}


@pytest.fixture(scope="module")
def hand_rlds(tmp_path_factory):
    """Three hydra-format episodes written with the Example message and hand TFRecord framing."""
    root = tmp_path_factory.mktemp("hand")
    d = root / SOURCE / "0.1.0"
    d.mkdir(parents=True)
    rng = np.random.default_rng(0)
    originals = []
    with open(d / f"{SOURCE}-train.tfrecord-00000-of-00001", "wb") as f:
        for i, T in enumerate((9, 12, 7)):
            frames = rng.integers(0, 255, (T, 16, 16, 3), dtype=np.uint8)
            wrist = rng.integers(0, 255, (T, 16, 16, 3), dtype=np.uint8)
            act = rng.normal(0, 0.1, (T, 7)).astype(np.float32)
            act[:, 6] = rng.integers(0, 2, T)  # stored closed=1 -> INV gives open=1
            text = f"pick up the block number {i}"
            ex = example_proto.Example()
            feat = ex.features.feature
            feat["steps/observation/image"].bytes_list.value.extend(_png(x) for x in frames)
            feat["steps/observation/wrist_image"].bytes_list.value.extend(_png(x) for x in wrist)
            feat["steps/action"].float_list.value.extend(act.reshape(-1).tolist())
            feat["steps/language_instruction"].bytes_list.value.extend([text.encode()] * T)
            for k, v in (("is_first", np.arange(T) == 0), ("is_last", np.arange(T) == T - 1),
                         ("is_terminal", np.arange(T) == T - 1)):
                feat[f"steps/{k}"].int64_list.value.extend(v.astype(int).tolist())
            data = ex.SerializeToString()
            length = struct.pack("<Q", len(data))
            f.write(length + struct.pack("<I", _masked(length)) + data + struct.pack("<I", _masked(data)))
            want = np.concatenate([act[:, :6], 1.0 - act[:, 6:]], axis=1)
            originals.append((frames, wrist, want, text))
    steps = _fd({"observation": _fd({"image": _leaf("image"), "wrist_image": _leaf("image")}),
                 "action": _leaf("tensor", shape=[7], dtype="float32"), "language_instruction": _leaf("text"),
                 "is_first": _leaf("tensor", dtype="bool"), "is_last": _leaf("tensor", dtype="bool"),
                 "is_terminal": _leaf("tensor", dtype="bool")})
    tree = _fd({"steps": {"pythonClassName": "tensorflow_datasets.core.features.dataset_feature.Dataset",
                          "sequence": {"feature": steps, "length": "-1"}}})
    (d / "features.json").write_text(json.dumps(tree))
    (d / "dataset_info.json").write_text(json.dumps({"name": SOURCE, "version": "0.1.0", "splits": [
        {"name": "train", "shardLengths": ["3"], "filepathTemplate": "{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}"}]}))
    out = root / "mcap"
    convert_source(str(root / SOURCE), SOURCE, str(out), progress=False)
    return root, out, originals


def test_hand_rlds_round_trips_through_mcap(hand_rlds):
    _, out, originals = hand_rlds
    shard = out / SOURCE / f"{SOURCE}-train-00000.mcap"
    assert verify_shard(str(shard))["episodes"] == 3
    with ShardReader(str(shard)) as sh:
        assert sh.roles == ("primary", "wrist")
        for e, (frames, wrist, want, text) in enumerate(originals):
            ep = sh.read_episode(e)
            assert ep.instruction == text and ep.num_steps == len(frames)
            np.testing.assert_array_equal(ep.actions, want.astype(np.float32))
            dec = ep.to_episode(lambda b: np.asarray(Image.open(io.BytesIO(b)).convert("RGB")))
            np.testing.assert_array_equal(dec.images, frames)
            np.testing.assert_array_equal(dec.actions, want[:-1])
            t = 4
            (data, fmt), = sh.frames(e, "wrist", [t])
            assert fmt == "png"
            np.testing.assert_array_equal(np.asarray(Image.open(io.BytesIO(data))), wrist[t])
    man = json.loads((out / SOURCE / "manifest.json").read_text())
    assert man["num_episodes"] == 3 and man["num_transitions"] == 8 + 11 + 6 and man["complete"]


def test_statistics_are_exact_and_stored(hand_rlds):
    _, out, originals = hand_rlds
    st = load_stats(str(out / SOURCE))
    allt = np.concatenate([w[:-1] for _, _, w, _ in originals]).astype(np.float64)
    np.testing.assert_allclose(st.low[:6], np.quantile(allt[:, :6], 0.01, axis=0), rtol=1e-6)
    np.testing.assert_allclose(st.high[:6], np.quantile(allt[:, :6], 0.99, axis=0), rtol=1e-6)
    assert (st.low[6], st.high[6]) == (0.0, 1.0) and st.zero_dims == ()
    s = source_stats([np.c_[np.ones((5, 3)), np.random.default_rng(1).normal(size=(5, 3)), np.zeros((5, 1))]],
                     source="c")
    assert s["constant_dims"] == [0, 1, 2] and s["num_transitions"] == 4


def test_samples_equal_the_original_arrays(hand_rlds):
    _, out, originals = hand_rlds
    space = TokenSpace.tiny()
    vis, txt = ColorGridTokenizer(space, patch=8), ByteTokenizer(space)
    H = 3
    stats = load_stats(str(out / SOURCE))
    pipe = build_pipeline(str(out), {SOURCE: 1.0}, encode_images=vis.encode, encode_text=txt.encode, space=space,
                          num_bins=32, horizon=H, tu_frames=3, image_size=16, ranks=[0], num_ranks=1,
                          per_rank_batch=4, seed=0, request_fn=lambda k: (("po", "wm", "gp", "tu")[k % 4], k // 4))
    instr = {text: np.asarray(txt.encode(text)) for *_, text in originals}
    for objective in ("po", "wm", "gp", "tu"):
        for rank, p, ref in pipe.refs(objective, 0):
            rng = np.random.default_rng([0, p])
            ex = pipe.builder.build(objective, ref, rng)
            frames, _, want, text = originals[ref.episode]
            T = len(frames) - 1
            np.testing.assert_array_equal(ex["instruction"], instr[text])
            if objective in ("po", "wm"):
                t = ref.t
                assert 0 <= t <= T - H
                chunk = want[t:t + H]
                np.testing.assert_array_equal(ex["actions"], tokenize_with_stats(chunk, stats, 32, space))
                np.testing.assert_allclose(ex["action_norm"], normalize_with_stats(chunk, stats).reshape(-1))
                np.testing.assert_array_equal(ex["image"], vis.encode(frames[t]))
                if objective == "wm":
                    np.testing.assert_array_equal(ex["next_image"], vis.encode(frames[t + H]))
            elif objective == "gp":
                np.testing.assert_array_equal(ex["image"], vis.encode(frames[0]))
                np.testing.assert_array_equal(ex["goal_image"], vis.encode(frames[T]))
            else:
                idx = np.linspace(0, T, 3).round().astype(int)
                np.testing.assert_array_equal(ex["frames"], vis.encode(frames[idx]))


def test_generated_multi_source_set_reads_back(tmp_path):
    made = write_synthetic_oxe(str(tmp_path / "rlds"), episodes_per_source=2, image_size=16, num_steps=6)
    for source in SYNTHETIC_SOURCES:
        directory, expected = made[source]
        convert_source(directory, source, str(tmp_path / "mcap"), progress=False)
        (shard,) = [f for f in os.listdir(tmp_path / "mcap" / source) if f.endswith(".mcap")]
        with ShardReader(str(tmp_path / "mcap" / source / shard)) as sh:
            for e, exp in enumerate(expected):
                ep = sh.read_episode(e)
                np.testing.assert_allclose(ep.actions, exp.actions, atol=2e-6)  # quaternion path: float32
                assert ep.instruction == exp.instruction
        # the kuka zlib state leaf and the code-point language decode without errors
        ds = RLDSDataset.open(directory)
        raw = next(ds.iter_episodes())
        if source == "kuka":
            assert raw.steps["observation/clip_function_input/base_pose_tool_reached"].shape == (7, 7)


def test_verify_and_reader_reject_damaged_shards(hand_rlds, tmp_path):
    _, out, _ = hand_rlds
    src = out / SOURCE / f"{SOURCE}-train-00000.mcap"
    data = src.read_bytes()
    trunc = tmp_path / "trunc.mcap"
    trunc.write_bytes(data[:len(data) // 2])
    with pytest.raises(ShardError):
        verify_shard(str(trunc))
    flipped = bytearray(data)
    flipped[len(data) // 3] ^= 0xFF  # inside the image chunks
    bad = tmp_path / "flip.mcap"
    bad.write_bytes(bytes(flipped))
    with pytest.raises(ShardError):
        verify_shard(str(bad))


def test_conversion_resumes_per_shard(hand_rlds):
    root, out, _ = hand_rlds
    shard = out / SOURCE / f"{SOURCE}-train-00000.mcap"
    mtime = os.path.getmtime(shard)
    m = convert_source(str(root / SOURCE), SOURCE, str(out), progress=False)
    assert m["shards"][0].get("resumed") and os.path.getmtime(shard) == mtime


def test_corrupt_rlds_shard_names_file_and_offset(hand_rlds, tmp_path):
    import shutil

    from dynin_jax.data.tfrecord import SkipReport, TFRecordError
    root, _, _ = hand_rlds
    copy = tmp_path / SOURCE
    shutil.copytree(root / SOURCE, copy)
    shard = copy / "0.1.0" / f"{SOURCE}-train.tfrecord-00000-of-00001"
    data = bytearray(shard.read_bytes())
    first_len = struct.unpack("<Q", bytes(data[:8]))[0]
    second = 16 + first_len
    data[second + 12 + 100] ^= 0x01  # a payload byte of episode 1
    shard.write_bytes(bytes(data))
    ds = RLDSDataset.open(str(copy))
    with pytest.raises(TFRecordError) as e:
        list(ds.iter_episodes())
    assert str(shard) in str(e.value) and f"byte offset {second}" in str(e.value) and e.value.index == 1
    skip = SkipReport()
    assert [ep.num_steps for ep in ds.iter_episodes(skip=skip)] == [9, 7] and skip.corrupt_records == 1
    with pytest.raises(TFRecordError, match="corrupt records? skipped|data CRC"):
        convert_source(str(copy), SOURCE, str(tmp_path / "out"), progress=False)
    m = convert_source(str(copy), SOURCE, str(tmp_path / "out2"), progress=False, skip_corrupt=True)
    assert m["num_episodes"] == 2 and m["conversion"]["corrupt_records_skipped"] == 1
