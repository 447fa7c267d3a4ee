"""Building blocks of the `dynin-mcap-v1` shard format shared by its writer, reader and verifier.

Schemas, the episode index entry, the checksums, and positional record reads. Every read here is an
`os.pread` at an absolute offset (no shared file position), so one open shard serves any number of
threads. Checks, and what each one protects:

    summary     footer `summary_crc` (CRC-32): chunk / attachment / metadata indexes
    chunk       `uncompressed_crc` (CRC-32) of its records: frames and /step messages read in bulk
    attachment  its record CRC (CRC-32): lowdim.npz
    frame       crc32c of each /obs/<role> message payload, stored in lowdim.npz as
                `frame_crc32c` uint32[N, R] (N steps of the shard, R = len(roles)): one frame read alone
    metadata    crc32c of the 'shard' + 'episode_index' metadata (MCAP gives metadata records no CRC),
                stored in lowdim.npz as `meta_crc32c` uint32[]
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import struct
import zlib
from typing import Iterator, Mapping

import crc32c as _crc32c
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory, timestamp_pb2
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.records import Attachment, Chunk
from mcap.stream_reader import get_chunk_data_stream

FORMAT = "dynin-mcap-v1"
EPISODE_STRIDE_NS = 1 << 40  # ~1100 s of episode time per slot
DEFAULT_CHUNK = 256 * 1024
IMAGE_SCHEMA = "foxglove.CompressedImage"
STEP_SCHEMA = "dynin_jax.Step"
MAGIC = b"\x89MCAP0\r\n"
FRAME_CRC = "frame_crc32c"
META_CRC = "meta_crc32c"
OP_MESSAGE, OP_CHUNK, OP_ATTACHMENT, OP_MESSAGE_INDEX, OP_FOOTER = 0x05, 0x06, 0x09, 0x07, 0x02
MESSAGE_HEADER = 22  # channel u16, sequence u32, log_time u64, publish_time u64
FOOTER_RECORD = 1 + 8 + 8 + 8 + 4


class ShardError(ValueError):
    """A shard that is missing, unfinished, corrupt or inconsistent with its index."""


# ---- schemas -------------------------------------------------------------------------------------
def _file_set(*files) -> bytes:
    fds = descriptor_pb2.FileDescriptorSet()
    for fd in files:
        p = descriptor_pb2.FileDescriptorProto()
        fd.CopyToProto(p)
        fds.file.append(p)
    return fds.SerializeToString()


def _step_file() -> descriptor_pb2.FileDescriptorProto:
    F = descriptor_pb2.FieldDescriptorProto
    fd = descriptor_pb2.FileDescriptorProto(name="dynin_jax/step.proto", package="dynin_jax", syntax="proto3")
    m = fd.message_type.add(name="Step")
    for name, num, typ, rep in (("action", 1, F.TYPE_FLOAT, True), ("proprio", 2, F.TYPE_FLOAT, True),
                                ("is_first", 3, F.TYPE_BOOL, False), ("is_last", 4, F.TYPE_BOOL, False),
                                ("is_terminal", 5, F.TYPE_BOOL, False), ("step", 6, F.TYPE_UINT32, False),
                                ("episode", 7, F.TYPE_UINT32, False)):
        m.field.add(name=name, number=num, type=typ, label=F.LABEL_REPEATED if rep else F.LABEL_OPTIONAL)
    return fd


_POOL = descriptor_pool.DescriptorPool()
_STEP_FD = _step_file()
_POOL.Add(_STEP_FD)
Step = message_factory.GetMessageClass(_POOL.FindMessageTypeByName("dynin_jax.Step"))
IMAGE_SCHEMA_DATA = _file_set(timestamp_pb2.DESCRIPTOR, CompressedImage.DESCRIPTOR.file)
STEP_SCHEMA_DATA = descriptor_pb2.FileDescriptorSet(file=[_STEP_FD]).SerializeToString()


@dataclasses.dataclass(frozen=True)
class EpisodeEntry:
    episode: int
    start_ns: int
    end_ns: int  # exclusive
    num_steps: int
    instruction: str
    source: str
    source_episode: str = ""

    def time_of(self, t: int, step_ns: int) -> int:
        return self.start_ns + t * step_ns


# ---- checksums -----------------------------------------------------------------------------------
def frame_checksum(payload: bytes) -> int:
    """crc32c of one /obs/<role> message payload (the serialized CompressedImage)."""
    return _crc32c.crc32c(payload)


def meta_checksum(shard_meta: Mapping[str, str], index_meta: Mapping[str, str]) -> int:
    """crc32c of the two metadata records, canonically serialized."""
    doc = json.dumps({"shard": dict(shard_meta), "episode_index": dict(index_meta)}, sort_keys=True)
    return _crc32c.crc32c(doc.encode())


# ---- positional reads ----------------------------------------------------------------------------
def pread_exact(fd: int, n: int, pos: int, path: str) -> bytes:
    data = os.pread(fd, n, pos)
    if len(data) != n:
        raise ShardError(f"{path}: short read of {n} bytes at offset {pos} (truncated?)")
    return data


def check_footer(fd: int, path: str) -> None:
    """Both magics present and the summary CRC right (raises ShardError naming which end is bad)."""
    size = os.fstat(fd).st_size
    if size < 2 * len(MAGIC) + FOOTER_RECORD:
        raise ShardError(f"{path}: {size} bytes, too short for an MCAP file (truncated?)")
    if os.pread(fd, len(MAGIC), 0) != MAGIC:
        raise ShardError(f"{path}: missing MCAP magic at the start (not an MCAP file?)")
    if os.pread(fd, len(MAGIC), size - len(MAGIC)) != MAGIC:
        raise ShardError(f"{path}: missing MCAP magic at the end (truncated, or the write never finished)")
    fpos = size - len(MAGIC) - FOOTER_RECORD
    footer = os.pread(fd, FOOTER_RECORD, fpos)
    op, length, summary_start, summary_offset_start, crc = struct.unpack("<BQQQI", footer)
    if op != OP_FOOTER or length != 20:
        raise ShardError(f"{path}: no MCAP footer before the end magic (truncated?)")
    if summary_start == 0:
        raise ShardError(f"{path} has no MCAP summary (unfinished write?)")
    if crc == 0:
        return  # written without CRCs
    if not 0 < summary_start <= fpos:
        raise ShardError(f"{path}: footer points at summary offset {summary_start} outside the file")
    got = zlib.crc32(pread_exact(fd, fpos - summary_start, summary_start, path))
    got = zlib.crc32(footer[:-4], got)
    if got != crc:
        raise ShardError(f"{path}: summary CRC mismatch (chunk/attachment indexes damaged); re-convert it")


def read_attachment(fd: int, offset: int, length: int, path: str, name: str) -> bytes:
    """The data of the attachment record at `offset`, after checking its CRC."""
    rec = pread_exact(fd, length, offset, path)
    if rec[0] != OP_ATTACHMENT:
        raise ShardError(f"{path}: attachment {name} index points at opcode {rec[0]} (offset {offset})")
    (crc,) = struct.unpack_from("<I", rec, len(rec) - 4)
    if crc and zlib.crc32(rec[9:-4]) != crc:
        raise ShardError(f"{path}: attachment {name} fails its CRC (damaged); re-convert the shard")
    try:
        att = Attachment.read(ReadDataStream(io.BytesIO(rec[9:])))
    except (McapError, struct.error, UnicodeDecodeError) as e:
        raise ShardError(f"{path}: attachment {name} does not parse ({e})") from e
    if att.name != name:
        raise ShardError(f"{path}: attachment index says {name!r}, record says {att.name!r}")
    return att.data


def read_chunk(fd: int, ci, path: str) -> tuple[bytes, bool | None]:
    """(uncompressed records of the chunk indexed by `ci`, CRC ok: True / False / None = no CRC)."""
    rec = pread_exact(fd, ci.chunk_length, ci.chunk_start_offset, path)
    if rec[0] != OP_CHUNK:
        raise ShardError(f"{path}: chunk index points at opcode {rec[0]} (offset {ci.chunk_start_offset})")
    try:
        chunk = Chunk.read(ReadDataStream(io.BytesIO(rec[9:])))
        stream, n = get_chunk_data_stream(chunk, validate_crc=False)
        data = stream.read(n)
    except (McapError, struct.error, UnicodeDecodeError, ValueError) as e:
        raise ShardError(f"{path}: chunk at offset {ci.chunk_start_offset} does not parse ({e})") from e
    if not chunk.uncompressed_crc:
        return data, None
    return data, zlib.crc32(data) == chunk.uncompressed_crc


def chunk_records_offset(ci) -> int:
    """File offset of the first record inside an uncompressed chunk (message index offsets count from it)."""
    return ci.chunk_start_offset + 1 + 8 + 8 + 8 + 8 + 4 + 4 + len(ci.compression) + 8


def iter_messages(records: bytes, path: str) -> Iterator[tuple[int, int, bytes]]:
    """(channel id, log time, payload) of each message record in a chunk's records."""
    pos, n = 0, len(records)
    while pos < n:
        if pos + 9 > n:
            raise ShardError(f"{path}: chunk records end inside a record header")
        op, length = struct.unpack_from("<BQ", records, pos)
        end = pos + 9 + length
        if end > n:
            raise ShardError(f"{path}: chunk record of {length} bytes runs past the chunk end")
        if op == OP_MESSAGE:
            if length < MESSAGE_HEADER:
                raise ShardError(f"{path}: message record of {length} bytes is shorter than its header")
            channel, _, log_time, _ = struct.unpack_from("<HIQQ", records, pos + 9)
            yield channel, log_time, records[pos + 9 + MESSAGE_HEADER:end]
        pos = end
