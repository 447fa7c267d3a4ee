"""Checksums of a checkpoint step: written once Orbax has finalized the step, checked before anything
restores, exports or loads it, so a changed, truncated or deleted byte is never used silently.

`<step>/checksums.json` (written atomically, after Orbax renamed the step into place):
  {"format": 1, "step": N,
   "files":  {path relative to the step: {"size": bytes, "crc32c": "8 hex"}},  every file of the step
   "arrays": {"params/blocks/q_proj/kernel": {"shape": [...], "dtype": "float32", "hash": "8 hex"}},
   "crc32c": crc32c of the canonical JSON of `files` and `arrays`}

File checksums catch any damage without knowing Orbax's layout (which differs between orbax-checkpoint
versions). Array hashes name the array whose values changed and check restored values against those
that were saved. The array hash is position-dependent and additive: every 32-bit word w at flat
index i (one per element; two for 8-byte dtypes) adds fmix(w ^ (i * GOLDEN + SEED)) (murmur3's
bijective finalizer) to a sum mod 2**32. Being a sum, it is computed shard by shard on device (no
host copy), chunk by chunk on host, in any order; fmix being a bijection, a change of any single
word always changes it (of several words: a 2**-32 chance to be missed, as for a CRC-32).
"""

from __future__ import annotations

import concurrent.futures
import itertools
import json
import math
import os
from typing import Any, Iterator

import crc32c
import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
import tensorstore as ts

from dynin_jax.io.files import atomic_json

FILENAME = "checksums.json"
FORMAT = 1
_GOLDEN, _M1, _M2 = 0x9E3779B9, 0x85EBCA6B, 0xC2B2AE35
_SEED = 0x243F6A88
_BLOCK_WORDS = 1 << 18  # host hashing: blocks of 1 MiB stay in cache
_READ_BYTES = 16 << 20


# ---- array hashes --------------------------------------------------------------------------------
def tree_key(path) -> str:
    """A pytree path as 'blocks/q_proj/kernel' (an nnx.Variable's trailing 'value' level, present in
    some flax versions' trees, is dropped, so checkpoints compare across them)."""
    names = []
    for e in path:
        for attr in ("key", "name", "idx"):
            if hasattr(e, attr):
                names.append(str(getattr(e, attr)))
                break
        else:
            names.append(str(e))
    if names and names[-1] == "value":
        names = names[:-1]
    return "/".join(names)


def _fmix(xp, h):
    h = h ^ (h >> xp.uint32(16))
    h = h * xp.uint32(_M1)
    h = h ^ (h >> xp.uint32(13))
    h = h * xp.uint32(_M2)
    return h ^ (h >> xp.uint32(16))


def _words_np(x: np.ndarray) -> np.ndarray:
    """The array's bits as uint32 words: one per element, two (trailing axis) for 8-byte dtypes."""
    x = np.ascontiguousarray(x)
    size = x.dtype.itemsize
    if size == 8:
        return x.view(np.uint32).reshape(*x.shape, 2)
    if size in (1, 2, 4):
        return x.view({1: np.uint8, 2: np.uint16, 4: np.uint32}[size]).astype(np.uint32, copy=False)
    raise TypeError(f"cannot hash dtype {x.dtype}")


def _words_jnp(x):
    size = jnp.dtype(x.dtype).itemsize
    if x.dtype == jnp.bool_:
        return x.astype(jnp.uint32)
    if size == 8:
        return jax.lax.bitcast_convert_type(x, jnp.uint32)
    return jax.lax.bitcast_convert_type(x, {1: jnp.uint8, 2: jnp.uint16, 4: jnp.uint32}[size]).astype(jnp.uint32)


def _strides(shape) -> list[int]:
    out, acc = [], 1
    for n in reversed(shape):
        out.append(acc)
        acc *= int(n)
    return out[::-1]


def _flat_sum(words: np.ndarray, first: int) -> int:
    """Sum of fmix(w ^ (i * GOLDEN + SEED)) over a C-contiguous run of words starting at flat index
    `first`, in cache-sized blocks with in-place ops (~1 GB/s; numpy temporaries would halve it)."""
    words = words.reshape(-1)
    total, n = 0, words.size
    if n == 0:
        return 0
    block = min(n, _BLOCK_WORDS)
    ramp = np.arange(block, dtype=np.uint32) * np.uint32(_GOLDEN)
    h, t = np.empty(block, np.uint32), np.empty(block, np.uint32)
    for s in range(0, n, block):
        w = words[s:s + block]
        hh, tt = h[:w.size], t[:w.size]
        np.add(ramp[:w.size], np.uint32(((first + s) * _GOLDEN + _SEED) & 0xFFFFFFFF), out=hh)
        np.bitwise_xor(hh, w, out=hh)
        for mult, shift in ((_M1, 16), (_M2, 13), (None, 16)):
            np.right_shift(hh, np.uint32(shift), out=tt)
            np.bitwise_xor(hh, tt, out=hh)
            if mult is not None:
                np.multiply(hh, np.uint32(mult), out=hh)
        total += int(hh.sum(dtype=np.uint64))
    return total


def region_sum(values: np.ndarray, start: tuple[int, ...], full_shape: tuple[int, ...]) -> int:
    """Partial sum of `values`, the block at `start` of an array of `full_shape`: the block is one
    contiguous run of the flat array per index of its axes before the last one narrower than the array."""
    words = _words_np(values)
    if words.ndim == len(full_shape) + 1:  # 8-byte dtype: the word axis
        start, full_shape = (*start, 0), (*full_shape, 2)
    if words.ndim == 0:
        return _flat_sum(words, 0)
    strides = _strides(full_shape)
    d = max([j for j in range(words.ndim) if words.shape[j] != full_shape[j]], default=0)
    total = 0
    for cell in np.ndindex(*words.shape[:d]):
        first = sum((s + c) * st for s, c, st in zip(start, cell, strides)) + start[d] * strides[d]
        total += _flat_sum(words[cell], first)
    return total


def _slabs(shape: tuple[int, ...]) -> Iterator[tuple[slice, ...]]:
    """Regions along axis 0 of at most ~64 MiB of words each (bounds the host copy of a slab)."""
    if not shape:
        yield ()
        return
    step = max(1, (16 << 20) // max(1, int(np.prod(shape[1:]))))
    for a in range(0, shape[0], step):
        yield (slice(a, min(a + step, shape[0])),) + tuple(slice(0, n) for n in shape[1:])


def finish(total: int) -> str:
    return f"{int(total) & 0xFFFFFFFF:08x}"


def host_hash(x) -> str:
    x = np.asarray(x)
    return finish(sum(region_sum(x[r], tuple(q.start for q in r), x.shape) for r in _slabs(x.shape)))


@jax.jit
def _device_sum(x):
    words = _words_jnp(x)
    idx = jnp.zeros(words.shape, jnp.uint32)
    for d, stride in enumerate(_strides(words.shape)):
        idx = idx + jax.lax.broadcasted_iota(jnp.uint32, words.shape, d) * jnp.uint32(stride % 2**32)
    return jnp.sum(_fmix(jnp, words ^ (idx * jnp.uint32(_GOLDEN) + jnp.uint32(_SEED))), dtype=jnp.uint32)


def _on_host(x) -> bool:
    return not isinstance(x, jax.Array) or (x.is_fully_addressable
                                            and all(d.platform == "cpu" for d in x.sharding.device_set))


def tree_hashes(tree, prefix: str) -> dict[str, dict[str, Any]]:
    """{prefix/key: {shape, dtype, hash}} of every array leaf. Accelerator arrays are hashed where they
    live (one small jitted reduction per leaf; host-offloaded leaves are moved to device one at a time);
    host arrays with numpy, in slabs."""
    out, pending = {}, []
    for path, x in jax.tree_util.tree_flatten_with_path(tree)[0]:
        if not hasattr(x, "dtype") and not isinstance(x, (int, float, bool, np.generic)):
            continue
        key = f"{prefix}/{tree_key(path)}" if path else prefix
        entry = {"shape": [int(n) for n in np.shape(x)], "dtype": str(np.dtype(x.dtype if hasattr(x, "dtype")
                                                                               else np.asarray(x).dtype))}
        if _on_host(x):
            entry["hash"] = host_hash(x)
        else:
            offloaded = getattr(x.sharding, "memory_kind", None) not in (None, "device")
            if offloaded:
                x = jax.device_put(x, x.sharding.with_memory_kind("device"))
            pending.append((entry, _device_sum(x)))
            if offloaded:  # one moved copy on device at a time
                jax.block_until_ready(pending[-1][1])
        out[key] = entry
    for entry, total in zip([e for e, _ in pending], jax.device_get([s for _, s in pending])):
        entry["hash"] = finish(total)
    return out


def compare_arrays(saved: dict[str, dict], restored: dict[str, dict]) -> list[str]:
    """Arrays present in both whose values differ (arrays restored as another dtype or shape, or not
    restored at all, cannot be compared here: the file checksums cover their stored bytes)."""
    bad = []
    for key, got in restored.items():
        want = saved.get(key)
        if want and want["dtype"] == got["dtype"] and want["shape"] == got["shape"] and want["hash"] != got["hash"]:
            bad.append(f"array {key}: values differ from those saved (hash {got['hash']}, saved {want['hash']})")
    return bad


# ---- file checksums ------------------------------------------------------------------------------
def file_crc(path: str) -> str:
    value = 0
    with open(path, "rb") as f:
        while block := f.read(_READ_BYTES):
            value = crc32c.crc32c(block, value=value)
    return f"{value:08x}"


def _crcs(root: str, rels: list[str]) -> dict[str, str]:
    with concurrent.futures.ThreadPoolExecutor(max_workers=min(8, os.cpu_count() or 1)) as pool:
        return dict(zip(rels, pool.map(lambda r: file_crc(os.path.join(root, r)), rels)))


def _body_crc(files: dict, arrays: dict) -> str:
    return f"{crc32c.crc32c(json.dumps([files, arrays], sort_keys=True).encode()):08x}"


def write(step_dir: str, step: int, arrays: dict[str, dict]) -> str:
    """Checksums every file under the finalized `step_dir` and writes `checksums.json` atomically."""
    rels = sorted(os.path.relpath(os.path.join(r, f), step_dir) for r, _, fs in os.walk(step_dir) for f in fs
                  if not (r == step_dir and (f == FILENAME or f.startswith(f".{FILENAME}."))))
    crcs = _crcs(step_dir, rels)
    files = {r: {"size": os.path.getsize(os.path.join(step_dir, r)), "crc32c": crcs[r]} for r in rels}
    doc = {"format": FORMAT, "step": int(step), "files": files, "arrays": arrays, "crc32c": _body_crc(files, arrays)}
    return atomic_json(os.path.join(step_dir, FILENAME), doc, fsync=True, indent=1, sort_keys=True)


def read(step_dir: str) -> dict | None:
    """The step's checksums, None when it has none; ValueError naming the file when they are damaged."""
    path = os.path.join(step_dir, FILENAME)
    if not os.path.exists(path):
        return None
    try:
        with open(path) as f:
            doc = json.load(f)
        files, arrays = doc["files"], doc["arrays"]
        ok = doc.get("format") == FORMAT and doc.get("crc32c") == _body_crc(files, arrays)
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{path} is damaged ({type(e).__name__}: {e})") from e
    if not ok:
        raise ValueError(f"{path} is damaged (format {doc.get('format')!r}, its own crc32c does not match)")
    return doc


def _in_items(rel: str, items) -> bool:
    parts = rel.split(os.sep)
    return len(parts) == 1 or parts[0] in items


def check_files(step_dir: str, doc: dict, items) -> tuple[dict[str, str], dict[str, str]]:
    """Compares the step's top-level files and those of `items` with `doc`. Returns ({file: line} of
    the missing or resized files, {file: line} of those whose bytes changed)."""
    lost, changed, present = {}, {}, []
    for r in sorted(r for r in doc["files"] if _in_items(r, items)):
        want = doc["files"][r]["size"]
        p = os.path.join(step_dir, r)
        if not os.path.isfile(p):
            lost[r] = f"file {r} is missing (saved with {want} bytes)"
        elif os.path.getsize(p) != want:
            lost[r] = f"file {r} has {os.path.getsize(p)} bytes, saved with {want}"
        else:
            present.append(r)
    for r, crc in _crcs(step_dir, present).items():
        if crc != doc["files"][r]["crc32c"]:
            changed[r] = f"file {r} changed since it was saved (crc32c {crc}, saved {doc['files'][r]['crc32c']})"
    return lost, changed


# ---- naming the damaged arrays -------------------------------------------------------------------
def open_stored_array(item_dir: str, keys: tuple[str, ...], shape, dtype):
    """A stored leaf as a TensorStore (read-only), or None when Orbax's layout is not one known here
    (zarr or zarr3 arrays inside OCDBT, or plain per-array directories)."""
    name, base = ".".join(keys), os.path.abspath(item_dir)
    for kv in ({"driver": "ocdbt", "base": f"file://{base}", "path": name},
               {"driver": "file", "path": os.path.join(base, name)}):
        for driver in ("zarr", "zarr3"):
            try:
                t = ts.open({"driver": driver, "kvstore": kv}, open=True, read=True).result()
            except Exception:  # not this layout; try the next
                continue
            if tuple(t.shape) == tuple(shape) and np.dtype(t.dtype.numpy_dtype) == np.dtype(dtype):
                return t
    return None


def chunk_regions(t) -> Iterator[tuple[slice, ...]]:
    """Regions of the TensorStore `t`, one per storage chunk, covering it once in C order."""
    shape = tuple(t.shape)
    layout = t.chunk_layout
    chunk = (layout.read_chunk.shape or layout.write_chunk.shape) if layout is not None else None
    chunk = tuple(int(c) if c else n for c, n in zip(chunk, shape)) if chunk else shape
    for cell in itertools.product(*[range(math.ceil(n / c)) for n, c in zip(shape, chunk)]):
        yield tuple(slice(i * c, min((i + 1) * c, n)) for i, c, n in zip(cell, chunk, shape))


def stored_leaves(item_dir: str) -> dict[str, tuple[tuple[str, ...], tuple[int, ...], np.dtype]]:
    """key -> (Orbax key path, shape, dtype) of every array leaf Orbax's metadata lists for the item."""
    md = ocp.PyTreeCheckpointer().metadata(item_dir)
    md = getattr(md, "item_metadata", md)
    tree = getattr(md, "tree", md)
    out = {}
    for p, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        if hasattr(leaf, "shape") and hasattr(leaf, "dtype"):
            keys = tuple(str(getattr(e, "key", getattr(e, "name", getattr(e, "idx", e)))) for e in p)
            out[tree_key(p)] = (keys, tuple(leaf.shape), np.dtype(leaf.dtype))
    return out


def damaged_arrays(step_dir: str, item: str, saved: dict[str, dict]) -> list[str]:
    """Which arrays of `item` read back values other than those saved, or cannot be read: each stored
    leaf is read through TensorStore one storage chunk at a time and hashed. Lines naming the arrays;
    one line saying why when they cannot be checked one by one here."""
    item_dir = os.path.join(step_dir, item)
    try:
        leaves = stored_leaves(item_dir)
    except Exception as e:  # the metadata itself may be what is damaged
        return [f"{item}: its array metadata cannot be read ({short_error(e)})"]
    bad, unknown = [], []
    for key, (keys, shape, dtype) in sorted(leaves.items()):
        name = f"{item}/{key}" if key else item
        want = saved.get(name)
        if want is None:
            continue
        t = open_stored_array(item_dir, keys, shape, dtype)
        if t is None:
            unknown.append(name)
            continue
        total = 0
        try:
            for region in chunk_regions(t):
                total += region_sum(np.asarray(t[region].read().result()), tuple(r.start for r in region), shape)
        except Exception as e:
            bad.append(f"array {name} cannot be read ({short_error(e, 160)})")
            continue
        if finish(total) != want["hash"]:
            bad.append(f"array {name}: stored values differ from those saved (hash {finish(total)}, "
                       f"saved {want['hash']})")
    if unknown and not bad:
        bad.append(f"{item}: {len(unknown)} array(s) could not be opened one by one to name the damaged one")
    return bad


def short_error(e: BaseException, limit: int = 400) -> str:
    """First line of an error (Orbax's carry pages of TensorStore detail), cut to `limit` characters."""
    text = (f"{type(e).__name__}: {e}".strip().splitlines() or [type(e).__name__])[0]
    return text if len(text) <= limit else text[:limit] + "..."
