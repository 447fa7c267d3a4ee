"""RLDS -> MCAP conversion faults, each written as the fault: an empty or short TFRecord against
dataset_info's 25 episodes, reruns after fixing it, and the converter CLI's one-line errors."""

import json
import os
import re
import shutil
import struct

import pytest

from dynin_jax.data.convert import ConvertError, convert_source, main
from dynin_jax.data.mcap_shards import ShardReader, ShardWriter
from dynin_jax.data.rlds import RLDSDataset
from dynin_jax.data.synthetic_oxe import write_synthetic_oxe

SOURCE = "fractal20220817_data"
N = 25


@pytest.fixture(scope="module")
def rlds(tmp_path_factory):
    root = tmp_path_factory.mktemp("rlds")
    made = write_synthetic_oxe(str(root), sources=(SOURCE,), episodes_per_source=N, image_size=8, num_steps=3,
                               episodes_per_shard=N)
    return made[SOURCE][0]


def _copy(rlds, tmp_path):
    d = tmp_path / "rlds"
    shutil.copytree(rlds, d)
    (tfrecord,) = RLDSDataset.open(str(d)).shard_paths("train")
    return str(d), tfrecord


def _records(path):
    """Byte offsets where each record of a TFRecord file starts, and the file size."""
    data = open(path, "rb").read()
    offs, pos = [], 0
    while pos < len(data):
        offs.append(pos)
        pos += 16 + struct.unpack_from("<Q", data, pos)[0]
    return offs, len(data)


def _nothing_half_done(out_dir):
    names = os.listdir(out_dir) if os.path.isdir(out_dir) else []
    assert not [n for n in names if n.endswith(".mcap") or ".tmp-" in n or n == "stats.json"], names
    if "manifest.json" in names:
        assert not json.load(open(os.path.join(out_dir, "manifest.json")))["complete"]


def test_empty_tfrecord_is_refused_and_a_rerun_after_the_fix_converts_it(rlds, tmp_path, capsys):
    d, tfrecord = _copy(rlds, tmp_path)
    good = open(tfrecord, "rb").read()
    open(tfrecord, "wb").close()  # the file exists, empty; dataset_info still says 25
    out = tmp_path / "out"
    says = f"{tfrecord}: 0 episode(s) read, dataset_info.json says {N} (shardLengths[0])"
    with pytest.raises(ConvertError, match="^" + re.escape(says)):
        convert_source(d, SOURCE, str(out), progress=False)
    _nothing_half_done(out / SOURCE)
    with pytest.raises(SystemExit) as e:
        main(["--rlds", d, "--source", SOURCE, "--out", str(out), "--no-progress"])
    err = capsys.readouterr().err.splitlines()
    assert e.value.code == 2 and len(err) == 1 and err[0].startswith("python -m dynin_jax.data.convert: error: ")
    assert says in err[0]
    # what the old converter left: a finished 0-episode shard, which a rerun must not keep as done
    target = out / SOURCE / f"{SOURCE}-train-00000.mcap"
    ShardWriter(str(target), source=SOURCE, hz=3, roles=["primary"], extra={"split": "train"}).close()
    open(tfrecord, "wb").write(good)  # the file is fixed
    m = convert_source(d, SOURCE, str(out), progress=False)
    assert m["complete"] and m["num_episodes"] == N and not m["shards"][0].get("resumed")
    assert m["shards"][0]["rlds_episodes"] == m["shards"][0]["rlds_episodes_expected"] == N
    with ShardReader(str(target)) as sh:
        assert len(sh.episodes) == N
    assert convert_source(d, SOURCE, str(out), progress=False)["shards"][0]["resumed"]  # now it is done


def test_short_tfrecord_is_refused(rlds, tmp_path):
    d, tfrecord = _copy(rlds, tmp_path)
    offs, _ = _records(tfrecord)
    with open(tfrecord, "r+b") as f:
        f.truncate(offs[-1])  # cut at a record boundary: every CRC checks, one episode is gone
    with pytest.raises(ConvertError, match=f"{N - 1} episode\\(s\\) read, dataset_info.json says {N}"):
        convert_source(d, SOURCE, str(tmp_path / "out"), progress=False)
    _nothing_half_done(tmp_path / "out" / SOURCE)


def test_shard_short_by_skipped_records_is_converted_again_after_the_fix(rlds, tmp_path):
    d, tfrecord = _copy(rlds, tmp_path)
    good = open(tfrecord, "rb").read()
    offs, _ = _records(tfrecord)
    bad = bytearray(good)
    bad[offs[3] + 12 + 20] ^= 0x01  # a payload byte of record 3
    open(tfrecord, "wb").write(bytes(bad))
    out = tmp_path / "out"
    m = convert_source(d, SOURCE, str(out), progress=False, skip_corrupt=True)
    assert m["num_episodes"] == N - 1 and m["short_shards"] == [f"{SOURCE}-train-00000.mcap"]
    assert m["shards"][0]["rlds_records_skipped"] == 1
    open(tfrecord, "wb").write(good)
    m = convert_source(d, SOURCE, str(out), progress=False, skip_corrupt=True)
    assert m["num_episodes"] == N and not m["shards"][0].get("resumed") and m["short_shards"] == []


@pytest.mark.parametrize("fault", ["source", "rlds", "split"])
def test_convert_cli_bad_input_is_one_line(rlds, tmp_path, capsys, fault):
    d, _ = _copy(rlds, tmp_path)
    args = {"--rlds": d, "--source": SOURCE, "--split": "train"}
    if fault == "source":
        args["--source"] = "fractal20220817_dta"
        says = "--source 'fractal20220817_dta' is not in the registry; did you mean 'fractal20220817_data'?"
    elif fault == "rlds":
        args["--rlds"] = str(tmp_path / "missing")
        says = f"RLDS dataset directory {tmp_path / 'missing'} does not exist"
    else:  # dataset_info lists a val split whose file is absent
        info_path = os.path.join(RLDSDataset.open(d).directory, "dataset_info.json")
        info = json.load(open(info_path))
        info["splits"].append({**info["splits"][0], "name": "val", "shardLengths": ["2"]})
        json.dump(info, open(info_path, "w"))
        args["--split"] = "val"
        says = "1 shard file(s) of split 'val' are missing, first"
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as e:
        main([x for kv in args.items() for x in kv] + ["--out", str(out), "--no-progress"])
    err = capsys.readouterr().err.splitlines()
    assert e.value.code == 2 and len(err) == 1, err
    assert err[0].startswith("python -m dynin_jax.data.convert: error: ") and says in err[0]
    assert not out.exists()  # checked before any output
