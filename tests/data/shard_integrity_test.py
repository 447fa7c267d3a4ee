"""Faults injected into MCAP shards, each written as the fault: every damaged byte that training or
`verify` reads is named (shard, episode, camera, step), never used; and one reader from many threads
reads exactly what one thread reads."""

import io
import json
import os
import re
import sys
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from dynin_jax.data import images as codec
from dynin_jax.data.mcap_shards import ShardError, ShardProblems, ShardReader, ShardWriter, main, verify_shard
from dynin_jax.data.shard_format import FRAME_CRC, META_CRC
from dynin_jax.data.transforms import StandardEpisode

ROLES = ("primary", "secondary")
E, T, S = 3, 5, 24


def _frame(e: int, r: int, t: int) -> np.ndarray:
    """A smooth, distinct picture per (episode, role, step): JPEG damage then often still decodes."""
    y, x = np.mgrid[:S, :S]
    img = np.stack([(x * 9 + 40 * e) % 256, (y * 7 + 60 * r) % 256, (x + y) * 3 + 11 * t], -1)
    return (img % 256).astype(np.uint8)


def _episodes():
    rng = np.random.default_rng(0)
    for e in range(E):
        frames = {role: [codec.encode_jpeg(_frame(e, r, t)) for t in range(T)] for r, role in enumerate(ROLES)}
        yield StandardEpisode("src", f"ep{e}", f"task {e}", rng.normal(size=(T, 7)).astype(np.float32), frames,
                              {r: "jpeg" for r in ROLES}, rng.normal(size=(T, 3)).astype(np.float32))


@pytest.fixture(scope="module")
def shard(tmp_path_factory):
    path = str(tmp_path_factory.mktemp("shard") / "src.mcap")
    with ShardWriter(path, source="src", hz=10, roles=ROLES, chunk_size=4096) as w:
        for ep in _episodes():
            w.add(ep)
    return path


def _copy(src: str, dst, edit=None) -> str:
    data = bytearray(open(src, "rb").read())
    if edit is not None:
        edit(data)
    dst.write_bytes(bytes(data))
    return str(dst)


def _flip_in(blob: bytes, data: bytearray) -> None:
    """Flip one byte inside `blob` (found in data) so that the JPEG still decodes, to other pixels."""
    at = data.find(blob)
    assert at > 0 and data.find(blob, at + 1) < 0
    good = codec.decode_image(blob)
    for k in range(len(blob) - 40, len(blob) // 2, -1):  # inside the entropy-coded scan
        bad = bytearray(blob)
        if bad[k] == 0xFF or bad[k] ^ 0x04 == 0xFF:
            continue
        bad[k] ^= 0x04
        try:
            img = codec.decode_image(bytes(bad))
        except ValueError:
            continue
        if not np.array_equal(img, good):
            data[at + k] ^= 0x04
            return
    raise AssertionError("no byte whose flip still decodes")


def test_one_reader_from_many_threads_reads_what_one_thread_reads(shard):
    with ShardReader(shard) as one:
        want = {("actions", e): one.actions(e).copy() for e in range(E)}
        want.update({("frames", e, r): one.frames(e, r, range(T)) for e in range(E) for r in ROLES})
        want.update({("episode", e): one.read_episode(e) for e in range(E)})
    shared = ShardReader(shard)  # fresh: its lazy caches fill while the threads race

    def job(key):
        if key[0] == "actions":
            return key, shared.actions(key[1]).copy()
        if key[0] == "frames":
            return key, shared.frames(key[1], key[2], range(T))
        return key, shared.read_episode(key[1])

    keys = [k for _ in range(60) for k in want]
    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # switch threads as often as possible
    try:
        with ThreadPoolExecutor(8) as pool:
            got = list(pool.map(job, keys))
    finally:
        sys.setswitchinterval(old)
        shared.close()
    assert len(got) == len(keys) == 60 * (E + E * len(ROLES) + E)
    for key, value in got:
        ref = want[key]
        if key[0] == "episode":
            np.testing.assert_array_equal(value.actions, ref.actions)
            np.testing.assert_array_equal(value.proprio, ref.proprio)
            assert value.frames == ref.frames and value.instruction == ref.instruction
        elif key[0] == "actions":
            np.testing.assert_array_equal(value, ref)
        else:
            assert value == ref


def test_flipped_byte_in_a_frame_that_still_decodes_is_named(shard, tmp_path):
    with ShardReader(shard) as sh:
        (blob, _), = sh.frames(1, "primary", [2])
    bad = _copy(shard, tmp_path / "flip.mcap", lambda d: _flip_in(blob, d))
    with ShardReader(bad) as sh:
        with pytest.raises(ShardError, match=r"flip\.mcap: episode 1 primary frame at step 2: .*crc32c"):
            sh.frames(1, "primary", [2])
        with pytest.raises(ShardError, match=r"episode 1 primary frame at step 2"):
            sh.images(1, "primary", [0, 2])  # the training path (decode + resize) reads through frames()
        with pytest.raises(ShardError, match="episode 1: chunk .* fails its CRC"):
            sh.read_episode(1)
        assert len(sh.frames(1, "primary", [0, 1, 3, 4])) == 4  # the undamaged frames still read
        assert sh.read_episode(0).num_steps == T
    with pytest.raises(ShardProblems) as e:
        verify_shard(bad)
    assert any("episode 1 /obs/primary step 2: frame bytes fail their crc32c" in p for p in e.value.problems)
    assert any("fails its CRC" in p for p in e.value.problems)


def test_damaged_secondary_camera_frame_is_noticed(shard, tmp_path):
    with ShardReader(shard) as sh:
        (blob, _), = sh.frames(2, "secondary", [4])
    bad = _copy(shard, tmp_path / "sec.mcap", lambda d: _flip_in(blob, d))
    with ShardReader(bad) as sh:
        assert len(sh.frames(2, "primary", range(T))) == T  # the other camera is fine
        with pytest.raises(ShardError, match="episode 2 secondary frame at step 4: .*crc32c"):
            sh.frames(2, "secondary", [4])
    with pytest.raises(ShardProblems, match=r"episode 2 /obs/secondary step 4: frame bytes fail"):
        verify_shard(bad)


def test_undecodable_jpeg_names_shard_episode_and_frame(tmp_path):
    path = str(tmp_path / "undecodable.mcap")
    eps = list(_episodes())
    eps[1].frames["primary"][3] = eps[1].frames["primary"][3][:60]  # cut short at conversion: checksum agrees
    with ShardWriter(path, source="src", hz=10, roles=ROLES) as w:
        for ep in eps:
            w.add(ep)
    with ShardReader(path) as sh:
        with pytest.raises(ShardError, match=r"undecodable\.mcap: episode 1 primary frame at step 3 does not "
                                             r"decode \(ValueError"):
            sh.images(1, "primary", [3])
        assert len(sh.images(1, "primary", [2, 4])) == 2
    with pytest.raises(ShardProblems, match="episode 1 /obs/primary step 3: frame does not decode"):
        verify_shard(path)


def _lowdim_bytes(path: str) -> bytes:
    with open(path, "rb") as f:
        (att,) = [a for a in make_reader(f).iter_attachments() if a.name == "lowdim.npz"]
    return att.data


def test_corrupt_lowdim_attachment_is_named_and_verify_checks_the_rest(shard, tmp_path):
    low = _lowdim_bytes(shard)
    with ShardReader(shard) as sh:
        (blob, _), = sh.frames(0, "secondary", [1])

    def damage(d):
        d[d.find(low) + len(low) // 2] ^= 0x10
        _flip_in(blob, d)  # and a frame: verify must report both

    bad = _copy(shard, tmp_path / "low.mcap", damage)
    with ShardReader(bad) as sh:
        for read in (lambda: sh.actions(0), lambda: sh.frames(1, "primary", [0]), lambda: sh.read_episode(2)):
            with pytest.raises(ShardError, match=r"low\.mcap: attachment lowdim\.npz fails its CRC"):
                read()
    with pytest.raises(ShardProblems) as e:
        verify_shard(bad)
    assert any(p.startswith("attachment lowdim.npz fails its CRC") for p in e.value.problems)
    # without lowdim there are no frame checksums: the damaged frame is caught by its chunk's CRC
    assert any(re.fullmatch(r"chunk \d+ \(episode 0, offset \d+\) fails its CRC \(damaged bytes\)", p)
               for p in e.value.problems)


def test_truncated_end_and_damaged_start_name_the_right_end(shard, tmp_path, capsys):
    cut = _copy(shard, tmp_path / "cut.mcap", lambda d: d.__delitem__(slice(len(d) - 100, None)))
    for fn in (ShardReader, verify_shard):
        with pytest.raises(ShardError, match=r"cut\.mcap: (1 problem\(s\): )?missing MCAP magic at the end "
                                             r"\(truncated"):
            fn(cut)
    head = _copy(shard, tmp_path / "head.mcap", lambda d: d.__setitem__(1, 0))
    with pytest.raises(ShardError, match="missing MCAP magic at the start"):
        ShardReader(head)
    assert main(["verify", cut, head, shard]) == 1  # every shard reported, the sound one too
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert [x["ok"] for x in lines] == [False, False, True] and lines[2]["images"] == E * T * len(ROLES)
    assert "at the end" in lines[0]["problems"][0] and "at the start" in lines[1]["problems"][0]


def test_verify_cli_bad_path_is_one_line(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["verify", str(tmp_path / "nope.mcap")])
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(err) == 1
    assert err[0] == f"python -m dynin_jax.data.mcap_shards: error: {tmp_path / 'nope.mcap'} does not exist"


def _without_checksums(src: str, dst: str) -> None:
    """Rewrite a shard as written before per-frame checksums (same messages, lowdim without them)."""
    with open(src, "rb") as f, open(dst, "wb") as out:
        r = make_reader(f)
        summary = r.get_summary()
        w = Writer(out, chunk_size=4096, compression=CompressionType.NONE)
        w.start(profile="", library="dynin_jax")
        schema = {sid: w.register_schema(s.name, s.encoding, s.data) for sid, s in summary.schemas.items()}
        chan = {cid: w.register_channel(c.topic, c.message_encoding, schema[c.schema_id], c.metadata)
                for cid, c in summary.channels.items()}
        episode = None
        for _, c, m in r.iter_messages():
            if episode is not None and m.log_time >> 40 != episode:
                w.flush()
            episode = m.log_time >> 40
            w.add_message(chan[c.id], log_time=m.log_time, publish_time=m.publish_time, data=m.data,
                          sequence=m.sequence)
        w.flush()
        (att,) = list(r.iter_attachments())
        with np.load(io.BytesIO(att.data)) as z:
            arrays = {k: z[k] for k in z.files if k not in (FRAME_CRC, META_CRC)}
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        w.add_attachment(0, 0, att.name, att.media_type, buf.getvalue())
        for m in r.iter_metadata():
            w.add_metadata(m.name, m.metadata)
        w.finish()


def test_shard_without_frame_checksums_reads_and_is_still_checked(shard, tmp_path):
    """Choice: older shards still read; a frame read alone is trusted after its chunk passes the CRC."""
    old = str(tmp_path / "old.mcap")
    _without_checksums(shard, old)
    with ShardReader(shard) as new, ShardReader(old) as sh:
        assert FRAME_CRC not in sh.lowdim()
        for e in range(E):
            assert sh.frames(e, "secondary", [0, 4]) == new.frames(e, "secondary", [0, 4])
            assert sh.read_episode(e).frames == new.read_episode(e).frames
        (blob, _), = sh.frames(1, "primary", [2])
    assert verify_shard(old)["images"] == E * T * len(ROLES)
    bad = _copy(old, tmp_path / "old_flip.mcap", lambda d: _flip_in(blob, d))
    with ShardReader(bad) as sh:
        with pytest.raises(ShardError, match=r"episode 1 primary frame at step 2: chunk \d+ .*fails its CRC"):
            sh.frames(1, "primary", [2])
        assert len(sh.frames(0, "primary", [2])) == 1
    with pytest.raises(ShardProblems, match=r"chunk \d+ \(episode 1, offset \d+\) fails its CRC"):
        verify_shard(bad)


def test_damaged_episode_index_metadata_is_caught(shard, tmp_path):
    def damage(d):
        at = d.find(b'"task 1"')
        d[at + 1:at + 5] = b"tusk"
    bad = _copy(shard, tmp_path / "meta.mcap", damage)
    with ShardReader(bad) as sh:
        assert sh.episodes[1].instruction == "tusk 1"  # the index parses; its checksum does not agree
        with pytest.raises(ShardError, match="metadata / episode index fails its checksum"):
            sh.frames(0, "primary", [0])


def test_writer_leaves_nothing_when_an_episode_is_malformed(tmp_path):
    path = tmp_path / "w.mcap"
    ep = next(_episodes())
    ep.frames["secondary"] = ep.frames["secondary"][:-1]
    with pytest.raises(ShardError, match="camera secondary has 4 frames for 5 steps"):
        with ShardWriter(str(path), source="src", hz=10, roles=ROLES) as w:
            w.add(ep)
    assert os.listdir(tmp_path) == []
