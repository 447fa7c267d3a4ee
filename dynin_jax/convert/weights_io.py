"""Sharded safetensors in the Hugging Face `save_pretrained` layout, written as a stream; readers
for safetensors (sharded or single) and `pytorch_model.bin`.

Writing: the shard plan (which tensor goes to which file, and every byte offset) is fixed up front
from shapes and dtypes, so each file is created with its header and final size, and tensors (or
blocks of them) are written in place as they are produced: host memory holds one block, never a
whole shard. The safetensors Python API serialises a complete dict at once, hence this small
writer; its files are read back with the library in the tests.
Shard rule as in `transformers` (`max_shard_size`, default 5GB = 5e9 bytes of tensor data): a tensor
opens a new shard when it would push the current one over the limit; one larger than the limit
gets a shard of its own.
"""

from __future__ import annotations

import json
import math
import os
import re

import ml_dtypes
import numpy as np

from dynin_jax.convert.errors import ConversionError

INDEX_NAME = "model.safetensors.index.json"
SINGLE_NAME = "model.safetensors"
BIN_NAME, BIN_INDEX_NAME = "pytorch_model.bin", "pytorch_model.bin.index.json"

DTYPES = {"F32": np.dtype(np.float32), "BF16": np.dtype(ml_dtypes.bfloat16), "F16": np.dtype(np.float16),
          "F64": np.dtype(np.float64)}
_DTYPE_NAMES = {v: k for k, v in DTYPES.items()}
_UNITS = {"": 1, "B": 1, "KB": 10**3, "MB": 10**6, "GB": 10**9, "TB": 10**12,
          "KIB": 2**10, "MIB": 2**20, "GIB": 2**30, "TIB": 2**40}


def parse_size(size: str | int) -> int:
    """'5GB' -> 5_000_000_000, '500MiB' -> 524288000, 1024 -> 1024 (transformers' convention)."""
    if isinstance(size, int):
        n = size
    else:
        m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*([a-zA-Z]*)\s*", str(size))
        if not m or m.group(2).upper() not in _UNITS:
            raise ValueError(f"shard size {size!r} must look like '5GB', '500MB', '2GiB' or a byte count")
        n = int(float(m.group(1)) * _UNITS[m.group(2).upper()])
    if n <= 0:
        raise ValueError(f"shard size {size!r} must be > 0 bytes")
    return n


def dtype_name(dtype) -> str:
    dt = np.dtype(dtype)
    if dt not in _DTYPE_NAMES:
        raise ValueError(f"dtype {dt} has no safetensors name; expected one of {sorted(map(str, DTYPES.values()))}")
    return _DTYPE_NAMES[dt]


def plan_shards(tensors: list[tuple[str, tuple[int, ...], np.dtype]], max_bytes: int) -> list[list[int]]:
    """Indices of `tensors` (name, shape, dtype) per shard, in order."""
    shards: list[list[int]] = []
    current = 0
    for i, (_, shape, dtype) in enumerate(tensors):
        n = math.prod(shape) * np.dtype(dtype).itemsize
        if not shards or (current + n > max_bytes and current > 0):
            shards.append([])
            current = 0
        shards[-1].append(i)
        current += n
    return shards


def shard_file_name(k: int, n: int) -> str:
    return f"model-{k + 1:05d}-of-{n:05d}.safetensors"


def _pwrite_all(fd: int, buf: memoryview, offset: int) -> None:
    """pwrite writes at most ~2 GiB per call on Linux: loop until the buffer is out."""
    buf = buf.cast("B")
    while len(buf):
        n = os.pwrite(fd, buf, offset)
        buf, offset = buf[n:], offset + n


class ShardedSafetensorsWriter:
    """Random-access writer of planned tensors into `directory` (shards of `max_shard_bytes`).

    Every shard file is created up front with its final header and size, so a tensor, or any
    block of one, can be written as soon as it is produced (`write`, `write_block`), in any order.
    `close` checks that each tensor received exactly its size in bytes, then writes the index.
    The caller makes `directory` atomic (a temporary directory renamed when complete).
    """

    def __init__(self, directory: str, tensors: list[tuple[str, tuple[int, ...], np.dtype]],
                 max_shard_bytes: int, metadata: dict[str, str] | None = None):
        self.directory = directory
        self.tensors = [(n, tuple(int(d) for d in s), np.dtype(t)) for n, s, t in tensors]
        names = [t[0] for t in self.tensors]
        if len(set(names)) != len(names):
            raise ValueError("ShardedSafetensorsWriter: duplicate tensor names")
        self.shards = plan_shards(self.tensors, max_shard_bytes)
        self.files = [shard_file_name(k, len(self.shards)) for k in range(len(self.shards))]
        self.metadata = {"format": "pt", **(metadata or {})}
        self._where: dict[str, tuple[int, int]] = {}  # name -> (shard, absolute byte offset)
        self._written = dict.fromkeys(names, 0)
        self._spec = {n: (s, t) for n, s, t in self.tensors}
        self._fds: list[int] = []
        try:
            for k in range(len(self.shards)):
                self._fds.append(self._create_shard(k))
        except BaseException:
            self.abort()
            raise

    @property
    def weight_map(self) -> dict[str, str]:
        return {self.tensors[i][0]: self.files[k] for k, idx in enumerate(self.shards) for i in idx}

    def _create_shard(self, k: int) -> int:
        header: dict = {"__metadata__": self.metadata}
        offset = 0
        for i in self.shards[k]:
            name, shape, dt = self.tensors[i]
            n = math.prod(shape) * dt.itemsize
            header[name] = {"dtype": dtype_name(dt), "shape": list(shape), "data_offsets": [offset, offset + n]}
            offset += n
        raw = json.dumps(header, separators=(",", ":")).encode()
        raw += b" " * (-len(raw) % 8)  # data starts 8-byte aligned, as the reference writer does
        start = 8 + len(raw)
        for name, entry in header.items():
            if name != "__metadata__":
                self._where[name] = (k, start + entry["data_offsets"][0])
        fd = os.open(os.path.join(self.directory, self.files[k]), os.O_RDWR | os.O_CREAT | os.O_TRUNC, 0o644)
        _pwrite_all(fd, memoryview(len(raw).to_bytes(8, "little") + raw), 0)
        os.ftruncate(fd, start + offset)
        return fd

    def write(self, name: str, array: np.ndarray) -> None:
        """The whole tensor."""
        self.write_block(name, (0,) * np.ndim(array), array)

    def write_block(self, name: str, start: tuple[int, ...], block: np.ndarray) -> None:
        """block = tensor[start[0]:start[0]+block.shape[0], ...] (cast to the planned dtype)."""
        if name not in self._spec:
            raise ValueError(f"ShardedSafetensorsWriter: {name!r} is not a planned tensor")
        shape, dt = self._spec[name]
        start, bshape = tuple(int(s) for s in start), tuple(block.shape)
        if len(start) != len(shape) or len(bshape) != len(shape) or any(
                s < 0 or s + b > n for s, b, n in zip(start, bshape, shape)):
            raise ValueError(f"ShardedSafetensorsWriter: block {bshape} at {start} does not fit {name} {shape}")
        data = np.ascontiguousarray(block, dtype=dt)
        if data.size == 0:
            return
        if self._written[name] + data.nbytes > math.prod(shape) * dt.itemsize:
            raise ValueError(f"ShardedSafetensorsWriter: {name} written more than once")
        k, base = self._where[name]
        n = len(shape)
        strides = [math.prod(shape[i + 1:]) for i in range(n)]
        # j = first axis after which the block spans the whole tensor: each index over the block's
        # axes before j is one contiguous run in the file (j = 0: the block is a single run)
        j = next((i for i in range(n) if bshape[i + 1:] == shape[i + 1:]), 0)
        runs = data.reshape(bshape[:j] + (-1,))
        for idx in np.ndindex(*bshape[:j]):
            elem = sum((start[i] + idx[i]) * strides[i] for i in range(j)) + (start[j] * strides[j] if n else 0)
            _pwrite_all(self._fds[k], runs[idx].view(np.uint8).data, base + elem * dt.itemsize)
        self._written[name] += data.nbytes

    def close(self) -> dict:
        """Checks completeness, syncs the shards and writes the index; returns the index dict."""
        short = [n for n, (s, t) in self._spec.items() if self._written[n] != math.prod(s) * t.itemsize]
        if short:
            raise ValueError(f"ShardedSafetensorsWriter: {len(short)} planned tensors were not fully "
                             f"written: {short[:5]}")
        for fd in self._fds:
            os.fsync(fd)
        self.abort()
        total = sum(math.prod(s) * t.itemsize for _, s, t in self.tensors)
        index = {"metadata": {"total_size": total}, "weight_map": self.weight_map}
        with open(os.path.join(self.directory, INDEX_NAME), "w") as f:
            json.dump(index, f, indent=2)
        return index

    def abort(self) -> None:
        for fd in self._fds:
            os.close(fd)
        self._fds = []


# ---- reading ------------------------------------------------------------------------------------

class WeightSource:
    """Tensors of a Hugging Face directory, read lazily one at a time.

    `entries` maps every key to (file, shape, safetensors dtype name); `problems` lists files that
    could not be read (truncated, not safetensors, index naming an absent file). `get(key)` returns
    a numpy array (bf16 as `ml_dtypes.bfloat16`).
    """

    def __init__(self, directory: str):
        self.directory = directory
        self.entries: dict[str, tuple[str, tuple[int, ...], str]] = {}
        self.problems: list[str] = []
        self.files: list[str] = []
        self._offsets: dict[str, int] = {}  # safetensors key -> absolute byte offset of its data
        self._bin: dict[str, dict] = {}
        self._discover()

    # discovery ---------------------------------------------------------------------------------
    def _discover(self) -> None:
        d = self.directory
        if os.path.exists(os.path.join(d, INDEX_NAME)):
            self._from_index(INDEX_NAME, self._scan_safetensors)
        elif os.path.exists(os.path.join(d, SINGLE_NAME)):
            self._scan_safetensors(SINGLE_NAME)
        elif os.path.exists(os.path.join(d, BIN_INDEX_NAME)):
            self._from_index(BIN_INDEX_NAME, self._scan_bin)
        elif os.path.exists(os.path.join(d, BIN_NAME)):
            self._scan_bin(BIN_NAME)
        else:
            raise ConversionError(f"no weights in {d}", f"expected one of {INDEX_NAME}, {SINGLE_NAME}, "
                                  f"{BIN_INDEX_NAME}, {BIN_NAME}")

    def _from_index(self, index_name: str, scan) -> None:
        path = os.path.join(self.directory, index_name)
        try:
            with open(path) as f:
                weight_map = json.load(f)["weight_map"]
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise ConversionError(f"cannot read {path}", f"{type(e).__name__}: {e}") from e
        for fname in dict.fromkeys(weight_map.values()):
            if not os.path.exists(os.path.join(self.directory, fname)):
                self.problems.append(f"{index_name} names {fname}, which does not exist")
            else:
                scan(fname)
        for key, fname in weight_map.items():
            if key not in self.entries and fname in self.files:
                self.problems.append(f"{index_name} maps {key} to {fname}, which does not hold it")
        listed = set(weight_map)
        for key in [k for k in self.entries if k not in listed]:
            self.problems.append(f"{key} is in {self.entries[key][0]} but not in {index_name}")

    def _add(self, key: str, fname: str, shape, dtype: str) -> None:
        if key in self.entries:
            self.problems.append(f"{key} appears in both {self.entries[key][0]} and {fname}")
            return
        self.entries[key] = (fname, tuple(int(s) for s in shape), dtype)

    def _scan_safetensors(self, fname: str) -> None:
        from safetensors import safe_open

        path = os.path.join(self.directory, fname)
        try:  # the library validates the header against the file size (truncation, overlaps)
            with safe_open(path, framework="np") as handle:
                infos = [(k, handle.get_slice(k)) for k in handle.keys()]
                infos = [(k, sl.get_shape(), sl.get_dtype()) for k, sl in infos]
            with open(path, "rb") as f:
                n = int.from_bytes(f.read(8), "little")
                header = json.loads(f.read(n))
        except Exception as e:  # SafetensorError is not exported under a stable name
            self.problems.append(f"{fname} ({os.path.getsize(path)} bytes) is not a readable safetensors "
                                 f"file, possibly truncated: {e}")
            return
        self.files.append(fname)
        for k, shape, dtype in infos:
            self._add(k, fname, shape, dtype)
            self._offsets[k] = 8 + n + int(header[k]["data_offsets"][0])

    def _read_safetensors(self, key: str, lo: int | None = None, hi: int | None = None) -> np.ndarray:
        # plain reads, not the library's memory map: mapped pages would stay resident (and count
        # as this process's memory) for as long as the file is open
        fname, shape, dtype = self.entries[key]
        if dtype not in DTYPES:
            raise ConversionError(f"cannot read {key} from {fname}", f"unsupported dtype {dtype}")
        dt = DTYPES[dtype]
        lo, hi = (0, shape[0] if shape else 1) if lo is None else (lo, hi)
        out_shape = (hi - lo,) + tuple(shape[1:]) if shape else ()
        out = np.empty(out_shape, dt)
        row = math.prod(shape[1:]) * dt.itemsize if shape else dt.itemsize
        view, filled = out.reshape(-1).view(np.uint8), 0
        with open(os.path.join(self.directory, fname), "rb", buffering=0) as f:
            f.seek(self._offsets[key] + lo * row)
            while filled < out.nbytes:  # one read returns at most ~2 GiB
                n = f.readinto(view[filled:])
                if not n:
                    raise ConversionError(f"cannot read {key} from {fname}", "the file ended early")
                filled += n
        return out

    def _scan_bin(self, fname: str) -> None:
        path = os.path.join(self.directory, fname)
        torch = _import_torch(f"reading {path}")
        try:
            try:
                state = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
            except RuntimeError:  # legacy (non-zip) files cannot be memory-mapped
                state = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as e:
            self.problems.append(f"{fname} could not be loaded by torch.load, possibly truncated: {e}")
            return
        self.files.append(fname)
        self._bin[fname] = state
        for k, t in state.items():
            self._add(k, fname, tuple(t.shape), _torch_dtype_name(t.dtype))

    # access ------------------------------------------------------------------------------------
    def get(self, key: str) -> np.ndarray:
        if key in self._offsets:
            return self._read_safetensors(key)
        return _torch_to_numpy(self._bin[self.entries[key][0]][key])

    def get_rows(self, key: str, lo: int, hi: int) -> np.ndarray:
        """Rows [lo, hi) of a tensor, read without loading the rest."""
        if key in self._offsets:
            return self._read_safetensors(key, lo, hi)
        return _torch_to_numpy(self._bin[self.entries[key][0]][key][lo:hi])

    def close(self) -> None:
        self._bin.clear()


def _import_torch(what: str):
    try:
        import torch
    except ImportError as e:
        raise ConversionError(f"{what} needs PyTorch", "install the torch extra: pip install -e '.[torch]' "
                              "(or convert the file to safetensors first)") from e
    return torch


def _torch_dtype_name(dtype) -> str:
    return {"torch.float32": "F32", "torch.bfloat16": "BF16", "torch.float16": "F16",
            "torch.float64": "F64"}.get(str(dtype), str(dtype))


def _torch_to_numpy(t) -> np.ndarray:
    import torch

    t = t.detach().cpu().contiguous()
    if t.dtype == torch.bfloat16:
        return t.view(torch.int16).numpy().view(ml_dtypes.bfloat16)
    return t.numpy()


def read_json(path: str, what: str) -> dict:
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError) as e:
        raise ConversionError(f"cannot read {what} {path}", f"{type(e).__name__}: {e}") from e
