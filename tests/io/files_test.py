"""Atomic writes, tested as the faults: a writer that fails mid-file, an object JSON cannot encode, a rename that
fails, a writer that never creates its file, a directory swap that fails half-way. Each time the target keeps its
old content and no temporary is left beside it."""

import json
import os
import stat

import numpy as np
import pytest

from dynin_jax.io import files


def _listing(d):
    return sorted(os.listdir(d))


def test_atomic_write_text_and_bytes_replace_the_file_and_leave_no_temporary(tmp_path):
    path = str(tmp_path / "sub" / "a.txt")  # the directory is created
    assert files.atomic_write(path, "héllo\n") == path
    assert open(path, "rb").read() == "héllo\n".encode()
    files.atomic_write(path, b"\x00\x01")
    assert open(path, "rb").read() == b"\x00\x01"
    assert _listing(tmp_path / "sub") == ["a.txt"]


def test_atomic_json_writes_what_json_dumps_gives(tmp_path):
    obj = {"b": [1, 2.5, None], "a": {"x": "y"}}
    path = files.atomic_json(str(tmp_path / "o.json"), obj, indent=1, sort_keys=True)
    assert open(path).read() == json.dumps(obj, indent=1, sort_keys=True)
    files.atomic_json(path, obj, fsync=True)
    assert json.load(open(path)) == obj


def test_a_writer_that_fails_mid_file_leaves_the_old_content(tmp_path):
    path = str(tmp_path / "a.bin")
    files.atomic_write(path, b"old")
    with pytest.raises(RuntimeError, match="disk gone"):
        with files.atomic_path(path) as tmp, open(tmp, "wb") as f:
            f.write(b"half of the new")
            raise RuntimeError("disk gone")
    assert open(path, "rb").read() == b"old" and _listing(tmp_path) == ["a.bin"]


def test_an_object_json_cannot_encode_writes_nothing(tmp_path):
    path = str(tmp_path / "s.json")
    files.atomic_json(path, {"ok": 1})
    with pytest.raises(TypeError):
        files.atomic_json(path, {"bad": object()})
    assert json.load(open(path)) == {"ok": 1} and _listing(tmp_path) == ["s.json"]


def test_a_failed_rename_removes_the_temporary(tmp_path, monkeypatch):
    path = str(tmp_path / "a.txt")
    files.atomic_write(path, "old")

    def no_replace(src, dst):
        raise OSError("rename refused")
    monkeypatch.setattr(os, "replace", no_replace)
    with pytest.raises(OSError, match="rename refused"):
        files.atomic_write(path, "new")
    assert open(path).read() == "old" and _listing(tmp_path) == ["a.txt"]


def test_atomic_path_with_a_suffix_serves_writers_that_append_one(tmp_path):
    path = str(tmp_path / "frames")  # np.savez would write frames.npz if given this name
    with files.atomic_path(path, suffix=".npz") as tmp:
        assert os.path.dirname(tmp) == str(tmp_path) and os.path.basename(tmp).startswith(".frames.tmp-")
        assert tmp.endswith(".npz")
        np.savez(tmp, x=np.arange(3))
    assert _listing(tmp_path) == ["frames"]
    np.testing.assert_array_equal(np.load(path)["x"], np.arange(3))


def test_a_writer_that_never_creates_its_file_fails_and_leaves_the_target(tmp_path):
    path = str(tmp_path / "v.mp4")
    files.atomic_write(path, b"old video")
    with pytest.raises(FileNotFoundError):
        with files.atomic_path(path, suffix=".mp4"):
            pass
    assert open(path, "rb").read() == b"old video" and _listing(tmp_path) == ["v.mp4"]


def test_files_get_the_mode_open_gives(tmp_path):
    plain = tmp_path / "plain"
    plain.write_text("x")
    files.atomic_write(str(tmp_path / "atomic"), "x")
    assert stat.S_IMODE(os.stat(tmp_path / "atomic").st_mode) == stat.S_IMODE(os.stat(plain).st_mode)


def test_atomic_dir_creates_and_replaces_a_directory(tmp_path):
    out = str(tmp_path / "export")
    with files.atomic_dir(out) as tmp:
        open(os.path.join(tmp, "a"), "w").write("1")
    assert _listing(out) == ["a"]
    with files.atomic_dir(out) as tmp:
        open(os.path.join(tmp, "b"), "w").write("2")
    assert _listing(out) == ["b"] and _listing(tmp_path) == ["export"]  # the old one is gone, no temporaries


def test_a_failed_directory_fill_leaves_the_old_directory(tmp_path):
    out = str(tmp_path / "export")
    with files.atomic_dir(out) as tmp:
        open(os.path.join(tmp, "a"), "w").write("1")
    with pytest.raises(ValueError, match="bad tensor"):
        with files.atomic_dir(out) as tmp:
            open(os.path.join(tmp, "b"), "w").write("2")
            raise ValueError("bad tensor")
    assert _listing(out) == ["a"] and _listing(tmp_path) == ["export"]


def test_a_failed_directory_swap_puts_the_old_directory_back(tmp_path, monkeypatch):
    out = str(tmp_path / "export")
    with files.atomic_dir(out) as tmp:
        open(os.path.join(tmp, "a"), "w").write("1")
    rename, calls = os.rename, []

    def swap_fails(src, dst):  # out -> aside works; the new directory -> out fails once
        calls.append(dst)
        if dst == out and calls.count(out) == 1:
            raise OSError("rename refused")
        rename(src, dst)
    monkeypatch.setattr(os, "rename", swap_fails)
    with pytest.raises(OSError, match="rename refused"):
        with files.atomic_dir(out) as tmp:
            open(os.path.join(tmp, "b"), "w").write("2")
    assert len(calls) == 3 and _listing(out) == ["a"] and _listing(tmp_path) == ["export"]
