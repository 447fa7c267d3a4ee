"""Atomic writes: the content goes to a temporary name beside the target and is renamed over it when complete
(`os.replace`, atomic on POSIX), so a crash or an error never leaves a half-written file that a later run trusts;
on an error the temporary is removed and the target keeps its old content.

    atomic_write(path, text | bytes)      a whole file
    atomic_json(path, obj, **json_kw)     json.dump(obj, **json_kw) as a whole file
    atomic_path(path, suffix=...)         a temporary name for writers that open the file themselves
                                          (a record stream; np.savez and video writers with their suffix)
    atomic_dir(path)                      a temporary directory that replaces the directory `path`

Temporary names are hidden and say what they are: `.<name>.tmp-<pid>-<random>[suffix]` in the target's
directory (created if missing). Files are created with the process umask, like `open(path, "w")`.
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import shutil
from typing import Any, Iterator


def temporary_name(path: str, suffix: str = "") -> str:
    """A new hidden name beside `path` (absolute) ending in `suffix`: none by default, so no listing of
    `*.json` or `*.mcap` picks it up; writers that choose a format by extension or append one (np.savez adds
    .npz, video writers) need theirs."""
    path = os.path.abspath(path)
    d, base = os.path.split(path)
    return os.path.join(d, f".{base}.tmp-{os.getpid()}-{secrets.token_hex(4)}{suffix}")


def _remove(path: str) -> None:
    if os.path.isdir(path) and not os.path.islink(path):
        shutil.rmtree(path, ignore_errors=True)
    elif os.path.lexists(path):
        os.unlink(path)


@contextlib.contextmanager
def atomic_path(path: str, *, suffix: str = "", fsync: bool = False) -> Iterator[str]:
    """`with atomic_path(p, suffix=".npz") as tmp: np.savez(tmp, ...)`: `tmp` (see `temporary_name`) replaces
    `p` when the block ends without an error (`fsync`: flush it to disk first); after an error it is removed.
    The writer must have created `tmp` (a FileNotFoundError names it otherwise)."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = temporary_name(path, suffix)
    try:
        yield tmp
        if fsync:
            fd = os.open(tmp, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        os.replace(tmp, path)
    except BaseException:
        _remove(tmp)
        raise


def atomic_write(path: str, data: str | bytes, *, fsync: bool = False) -> str:
    """Writes `data` (str as UTF-8) to `path` atomically. Returns `path`."""
    with atomic_path(path, fsync=fsync) as tmp, open(tmp, "xb") as f:
        f.write(data.encode() if isinstance(data, str) else data)
    return path


def atomic_json(path: str, obj: Any, *, fsync: bool = False, **json_kw) -> str:
    """Writes `json.dumps(obj, **json_kw)` (e.g. indent=1, sort_keys=True; no trailing newline) to `path`
    atomically; an object JSON cannot encode raises before anything is written. Returns `path`."""
    return atomic_write(path, json.dumps(obj, **json_kw), fsync=fsync)


@contextlib.contextmanager
def atomic_dir(path: str) -> Iterator[str]:
    """`with atomic_dir(out) as tmp:` fill the new empty directory `tmp`; when the block ends without an error
    it takes the place of `out` (an existing `out` is renamed aside first and removed after the swap); after an
    error `tmp` is removed and `out` is left as it was."""
    path = os.path.abspath(path)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    tmp, old = temporary_name(path), None
    os.mkdir(tmp)
    try:
        yield tmp
        if os.path.lexists(path):
            old = temporary_name(path, ".old")
            os.rename(path, old)
        os.rename(tmp, path)
    except BaseException:
        if old and not os.path.lexists(path):  # the swap itself failed: put the old directory back
            os.rename(old, path)
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if old:
        _remove(old)
