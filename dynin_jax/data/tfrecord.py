"""TFRecord framing without TensorFlow (reference oxe_data.md §1.2).

A record file is a plain concatenation of records, little-endian, no header:

    uint64 length | uint32 masked_crc32c(length bytes) | data[length] | uint32 masked_crc32c(data)

CRC32C is the Castagnoli polynomial (`crc32c` package, hardware accelerated); the mask is
`((crc >> 15) | (crc << 17)) + 0xA282EAD8 mod 2^32`. Files are streamed record by record; a bad CRC or
a short read raises `TFRecordError` naming file, record index and byte offset, or, when the caller asks
to skip, is counted in a `SkipReport` and reading goes on at the next valid record.
"""

from __future__ import annotations

import dataclasses
import gzip
import io
import os
import struct
from typing import BinaryIO, Iterable, Iterator

import crc32c as _crc32c

from dynin_jax.io.files import atomic_path

MASK_DELTA = 0xA282EAD8
HEADER = 12  # length (8) + length crc (4)
_U32 = 0xFFFFFFFF
_RESYNC_WINDOW = 1 << 20


def crc32c(data: bytes) -> int:
    return _crc32c.crc32c(data)


def mask_crc(crc: int) -> int:
    return ((((crc >> 15) | (crc << 17)) & _U32) + MASK_DELTA) & _U32


def unmask_crc(masked: int) -> int:
    rot = (masked - MASK_DELTA) & _U32
    return ((rot >> 17) | (rot << 15)) & _U32


def masked_crc32c(data: bytes) -> int:
    return mask_crc(crc32c(data))


class TFRecordError(ValueError):
    """A corrupt or truncated record: `path`, `index` (record number) and `offset` (byte offset)."""

    def __init__(self, path: str, index: int, offset: int, what: str):
        self.path, self.index, self.offset, self.what = path, index, offset, what
        super().__init__(f"{path}: record {index} at byte offset {offset}: {what}")


@dataclasses.dataclass
class SkipReport:
    """What a skipping reader left out (filled in place while iterating)."""

    corrupt_records: int = 0
    truncated_files: int = 0
    skipped_bytes: int = 0
    errors: list = dataclasses.field(default_factory=list)  # TFRecordError instances, in order

    def add(self, err: TFRecordError, skipped: int, truncated: bool = False) -> None:
        self.errors.append(err)
        self.skipped_bytes += skipped
        if truncated:
            self.truncated_files += 1
        else:
            self.corrupt_records += 1

    @property
    def total(self) -> int:
        return self.corrupt_records + self.truncated_files


def encode_record(data: bytes) -> bytes:
    length = struct.pack("<Q", len(data))
    return b"".join((length, struct.pack("<I", masked_crc32c(length)), data,
                     struct.pack("<I", masked_crc32c(data))))


def write_records(path: str, records: Iterable[bytes]) -> int:
    """Write records atomically (temp name + rename); returns the number written."""
    n = 0
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        for r in records:
            f.write(encode_record(r))
            n += 1
    return n


def _open(path: str) -> BinaryIO:
    f = open(path, "rb")
    magic = f.read(2)
    f.seek(0)
    if magic == b"\x1f\x8b":  # GZIP record file; offsets are then uncompressed offsets
        return gzip.GzipFile(fileobj=f)  # type: ignore[return-value]
    return f


def _valid_header(buf: bytes, pos: int) -> int | None:
    """Payload length if buf[pos:pos+12] is a header whose length CRC checks, else None."""
    if pos + HEADER > len(buf):
        return None
    (masked,) = struct.unpack_from("<I", buf, pos + 8)
    if masked_crc32c(buf[pos:pos + 8]) != masked:
        return None
    return struct.unpack_from("<Q", buf, pos)[0]


def _resync(f: BinaryIO, start: int, size: int | None) -> int | None:
    """Byte offset of the next plausible record header at or after `start`, or None."""
    pos = start
    while True:
        f.seek(pos)
        buf = f.read(_RESYNC_WINDOW + HEADER)
        if len(buf) < HEADER:
            return None
        for i in range(len(buf) - HEADER + 1):
            n = _valid_header(buf, i)
            if n is not None and (size is None or pos + i + HEADER + n + 4 <= size):
                return pos + i
        pos += len(buf) - HEADER + 1


def iter_records(path: str, *, verify: bool = True, skip: SkipReport | None = None,
                 start_offset: int = 0) -> Iterator[tuple[int, bytes]]:
    """Yields (byte_offset, payload) for each record of `path`.

    verify: check both CRCs (the framing CRC is always checked when skipping, to resynchronize).
    skip: None raises TFRecordError on the first bad record; a SkipReport counts and skips instead.
    """
    with _open(path) as f:
        size = os.fstat(f.fileno()).st_size if isinstance(f, io.BufferedReader) else None
        offset, index = start_offset, 0
        f.seek(offset)
        while True:
            header = f.read(HEADER)
            if not header:
                return
            err = None
            if len(header) < HEADER:
                err = TFRecordError(path, index, offset, f"truncated header ({len(header)} of 12 bytes)")
            else:
                (length,) = struct.unpack_from("<Q", header, 0)
                (length_crc,) = struct.unpack_from("<I", header, 8)
                if (verify or skip is not None) and masked_crc32c(header[:8]) != length_crc:
                    err = TFRecordError(path, index, offset, "length CRC mismatch (corrupt header)")
                elif size is not None and offset + HEADER + length + 4 > size:
                    err = TFRecordError(path, index, offset, f"truncated record: needs {length + 16} "
                                        f"bytes, file has {size - offset} left")
            if err is None:
                data = f.read(length)
                footer = f.read(4)
                if len(data) < length or len(footer) < 4:
                    err = TFRecordError(path, index, offset, f"truncated record: needs {length + 16} "
                                        f"bytes, got {HEADER + len(data) + len(footer)}")
                elif verify and masked_crc32c(data) != struct.unpack("<I", footer)[0]:
                    err = TFRecordError(path, index, offset, "data CRC mismatch (corrupt payload)")
                    if skip is not None:  # header is sound: skip exactly this record
                        skip.add(err, HEADER + length + 4)
                        offset += HEADER + length + 4
                        index += 1
                        continue
                else:
                    yield offset, data
                    offset += HEADER + length + 4
                    index += 1
                    continue
            if skip is None:
                raise err
            truncated = err.what.startswith("truncated")
            nxt = None if (truncated or size is None) else _resync(f, offset + 1, size)
            if nxt is None:
                skip.add(err, (size - offset) if size is not None else 0, truncated=truncated)
                return
            skip.add(err, nxt - offset)
            offset = nxt
            index += 1
            f.seek(offset)
