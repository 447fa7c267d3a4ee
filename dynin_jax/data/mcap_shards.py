"""MCAP episode shards: the converted, standardized form of every source (SPEC §6).

Shard format `dynin-mcap-v1` (one file per (source, RLDS shard); opens in Foxglove):

    topics   /obs/<role>   foxglove.CompressedImage (protobuf): the source's JPEG/PNG bytes unchanged,
                           format "jpeg" | "png", frame_id = role (primary, secondary, wrist)
             /step         dynin_jax.Step (protobuf): standardized 7-D action, proprio, flags, step index
    time     log_time = episode * EPISODE_STRIDE_NS + t * step_ns (step_ns = round(1e9 / hz)); episode
             time ranges never overlap, and each episode ends with a chunk flush, so one episode (or one
             frame) is read by seeking only the chunks of its time range
    metadata "shard"          source, format, hz, step_ns, roles, channel_order, num_episodes, num_steps
             "episode_index"  {"episodes": JSON list of {episode, start_ns, end_ns, num_steps,
                              instruction, source, source_episode}}   (read with the summary; no scan)
    attachment "lowdim.npz"   actions float32[N, 7], proprio float32[N, p] (if any), episode_starts
                              int64[E + 1]: all low-dim arrays of the shard, for statistics and for the
                              pipeline (which reads actions without touching image chunks)

Images are stored uncompressed (JPEG/PNG do not compress further); chunk_size bounds the bytes read
for one frame. Writers go to a temporary name and rename after `finish()`; `verify_shard` reads a
shard end to end (CRCs, index, counts, decodable images, /step == lowdim).
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import json
import os
import struct
import sys
from typing import Any, Iterable, Sequence

import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory, timestamp_pb2
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from dynin_jax.data.transforms import StandardEpisode

FORMAT = "dynin-mcap-v1"
EPISODE_STRIDE_NS = 1 << 40  # ~1100 s of episode time per slot
DEFAULT_CHUNK = 256 * 1024
IMAGE_SCHEMA = "foxglove.CompressedImage"
STEP_SCHEMA = "dynin_jax.Step"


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
_IMAGE_SCHEMA_DATA = _file_set(timestamp_pb2.DESCRIPTOR, CompressedImage.DESCRIPTOR.file)
_STEP_SCHEMA_DATA = descriptor_pb2.FileDescriptorSet(file=[_STEP_FD]).SerializeToString()


# ---- writer --------------------------------------------------------------------------------------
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


class ShardWriter:
    """Writes StandardEpisodes of one source into `path` (atomic: `path.tmp-PID`, renamed on close)."""

    def __init__(self, path: str, *, source: str, hz: float | None, roles: Sequence[str],
                 channel_order: str = "rgb", chunk_size: int = DEFAULT_CHUNK, extra: dict | None = None):
        self.path, self.source, self.roles = path, source, tuple(roles)
        self.hz = float(hz) if hz else 10.0
        self.step_ns = int(round(1e9 / self.hz))
        self.channel_order, self.extra = channel_order, dict(extra or {})
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        self._tmp = f"{path}.tmp-{os.getpid()}"
        self._f = open(self._tmp, "wb")
        self._w = Writer(self._f, chunk_size=chunk_size, compression=CompressionType.NONE)
        self._w.start(profile="", library="dynin_jax")
        img = self._w.register_schema(IMAGE_SCHEMA, "protobuf", _IMAGE_SCHEMA_DATA)
        step = self._w.register_schema(STEP_SCHEMA, "protobuf", _STEP_SCHEMA_DATA)
        self._chan = {r: self._w.register_channel(f"/obs/{r}", "protobuf", img, {"role": r}) for r in self.roles}
        self._chan["/step"] = self._w.register_channel("/step", "protobuf", step)
        self.entries: list[EpisodeEntry] = []
        self._actions: list[np.ndarray] = []
        self._proprio: list[np.ndarray] = []
        self._closed = False

    def add(self, ep: StandardEpisode) -> EpisodeEntry:
        T = ep.num_steps
        if T * self.step_ns >= EPISODE_STRIDE_NS:
            raise ShardError(f"{self.path}: episode {ep.episode_id} has {T} steps at {self.hz} Hz, longer "
                             f"than the {EPISODE_STRIDE_NS / 1e9:.0f} s episode slot")
        missing = [r for r in self.roles if r not in ep.frames]
        if missing:
            raise ShardError(f"{self.path}: episode {ep.episode_id} lacks cameras {missing}")
        e = len(self.entries)
        start = e * EPISODE_STRIDE_NS
        for t in range(T):
            ts = start + t * self.step_ns
            stamp = timestamp_pb2.Timestamp(seconds=ts // 1_000_000_000, nanos=ts % 1_000_000_000)
            for r in self.roles:
                data = ep.frames[r][t]
                msg = CompressedImage(timestamp=stamp, frame_id=r, data=data, format=ep.formats[r])
                self._w.add_message(self._chan[r], log_time=ts, publish_time=ts, data=msg.SerializeToString(),
                                    sequence=t)
            s = Step(action=ep.actions[t].tolist(), is_first=t == 0, is_last=t == T - 1,
                     is_terminal=t == T - 1, step=t, episode=e)
            if ep.proprio is not None:
                s.proprio.extend(ep.proprio[t].tolist())
            self._w.add_message(self._chan["/step"], log_time=ts, publish_time=ts, data=s.SerializeToString(),
                                sequence=t)
        self._w.flush()  # chunks never straddle episodes
        entry = EpisodeEntry(e, start, start + T * self.step_ns, T, ep.instruction, ep.source, ep.episode_id)
        self.entries.append(entry)
        self._actions.append(ep.actions.astype(np.float32))
        if ep.proprio is not None:
            self._proprio.append(ep.proprio.astype(np.float32))
        return entry

    def close(self) -> str:
        if self._closed:
            return self.path
        lengths = [e.num_steps for e in self.entries]
        buf = io.BytesIO()
        arrays = {"actions": np.concatenate(self._actions) if self._actions else np.zeros((0, 7), np.float32),
                  "episode_starts": np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)}
        if self._proprio:
            arrays["proprio"] = np.concatenate(self._proprio)
        np.savez(buf, **arrays)
        self._w.add_attachment(0, 0, "lowdim.npz", "application/x-npz", buf.getvalue())
        meta = {"source": self.source, "format": FORMAT, "hz": repr(self.hz), "step_ns": str(self.step_ns),
                "roles": json.dumps(self.roles), "channel_order": self.channel_order,
                "num_episodes": str(len(self.entries)), "num_steps": str(sum(lengths)),
                **{k: v if isinstance(v, str) else json.dumps(v) for k, v in self.extra.items()}}
        self._w.add_metadata("shard", meta)
        self._w.add_metadata("episode_index", {"episodes": json.dumps([dataclasses.asdict(e) for e in self.entries])})
        self._w.finish()
        self._f.close()
        os.replace(self._tmp, self.path)
        self._closed = True
        return self.path

    def abort(self) -> None:
        if not self._closed:
            self._f.close()
            if os.path.exists(self._tmp):
                os.remove(self._tmp)
            self._closed = True

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.close()
        else:
            self.abort()


# ---- reader --------------------------------------------------------------------------------------
class ShardReader:
    """Random access into one shard: the episode index from the summary, frames by time range."""

    def __init__(self, path: str):
        if not os.path.exists(path):
            raise ShardError(f"shard {path} does not exist")
        self.path = path
        self._f = open(path, "rb")
        try:
            self._r = make_reader(self._f)
            summary = self._r.get_summary()
            if summary is None:
                raise ShardError(f"{path} has no MCAP summary (unfinished write?)")
            meta = {m.name: m.metadata for m in self._r.iter_metadata()}
        except ShardError:
            self._f.close()
            raise
        except Exception as e:
            self._f.close()
            raise ShardError(f"{path} is not a readable MCAP file ({type(e).__name__}: {e})") from e
        if "shard" not in meta or "episode_index" not in meta:
            self._f.close()
            raise ShardError(f"{path}: no 'shard'/'episode_index' metadata: not a {FORMAT} shard")
        m = meta["shard"]
        if m.get("format") != FORMAT:
            self._f.close()
            raise ShardError(f"{path}: format {m.get('format')!r}, expected {FORMAT!r}")
        self.meta = m
        self.source = m["source"]
        self.step_ns = int(m["step_ns"])
        self.roles = tuple(json.loads(m["roles"]))
        self.channel_order = m.get("channel_order", "rgb")
        self.episodes = [EpisodeEntry(**d) for d in json.loads(meta["episode_index"]["episodes"])]
        self._lowdim: dict[str, np.ndarray] | None = None
        # direct frame access: chunk index + per-channel message index -> file offset (uncompressed chunks)
        chunks = sorted(summary.chunk_indexes, key=lambda c: c.message_start_time)
        self._chunks = chunks
        self._chunk_start = np.array([c.message_start_time for c in chunks], np.int64)
        self._chunk_end = np.array([c.message_end_time for c in chunks], np.int64)
        self._direct = bool(chunks) and all(c.compression == "" for c in chunks)
        self._channel = {ch.topic: cid for cid, ch in summary.channels.items()}
        self._msg_index: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}

    def close(self) -> None:
        self._f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __getstate__(self):  # readers travel into Grain workers by path
        return {"path": self.path}

    def __setstate__(self, state):
        self.__init__(state["path"])

    def lowdim(self) -> dict[str, np.ndarray]:
        if self._lowdim is None:
            for att in self._r.iter_attachments():
                if att.name == "lowdim.npz":
                    with np.load(io.BytesIO(att.data)) as z:
                        self._lowdim = {k: z[k] for k in z.files}
                    break
            else:
                raise ShardError(f"{self.path}: attachment lowdim.npz is missing")
        return self._lowdim

    def actions(self, episode: int) -> np.ndarray:
        """float32[T, 7] standardized actions of one episode (from the low-dim attachment)."""
        low = self.lowdim()
        s = low["episode_starts"]
        return low["actions"][s[episode]:s[episode + 1]]

    def role_for(self, role: str) -> str:
        """`role`, or the wrist view for sources that have no such camera (nyu_door, gnm)."""
        if role in self.roles:
            return role
        for alt in ("primary", "wrist", "secondary"):
            if alt in self.roles:
                return alt
        raise ShardError(f"{self.path}: no camera for role {role!r} (has {self.roles})")

    def _pread(self, n: int, pos: int) -> bytes:
        data = os.pread(self._f.fileno(), n, pos)
        if len(data) != n:
            raise ShardError(f"{self.path}: short read of {n} bytes at offset {pos} (truncated?)")
        return data

    def _message_index(self, chunk: int, channel: int) -> tuple[np.ndarray, np.ndarray]:
        key = (chunk, channel)
        if key not in self._msg_index:
            ci = self._chunks[chunk]
            if channel not in ci.message_index_offsets:
                self._msg_index[key] = (np.zeros(0, np.int64), np.zeros(0, np.int64))
            else:
                pos = ci.message_index_offsets[channel]
                op, length = struct.unpack("<BQ", self._pread(9, pos))
                if op != 0x07:
                    raise ShardError(f"{self.path}: no message index record at offset {pos}")
                body = self._pread(length, pos + 9)
                pairs = np.frombuffer(body, "<u8", offset=6).reshape(-1, 2)
                self._msg_index[key] = (pairs[:, 0].astype(np.int64), pairs[:, 1].astype(np.int64))
        return self._msg_index[key]

    def _frame_direct(self, topic: str, ts: int) -> bytes | None:
        """Message payload of `topic` at log time ts, read straight from the file (2 reads)."""
        c = int(np.searchsorted(self._chunk_start, ts, side="right")) - 1
        while c >= 0 and self._chunk_start[c] <= ts:  # chunks of one episode are disjoint in time
            if ts <= self._chunk_end[c]:
                times, offs = self._message_index(c, self._channel[topic])
                i = int(np.searchsorted(times, ts))
                if i < len(times) and times[i] == ts:
                    ci = self._chunks[c]
                    # chunk record: opcode, length, start, end, uncompressed size, crc, compression, records length
                    pos = ci.chunk_start_offset + 1 + 8 + 8 + 8 + 8 + 4 + 4 + len(ci.compression) + 8 + int(offs[i])
                    op, length = struct.unpack("<BQ", self._pread(9, pos))
                    if op != 0x05:
                        raise ShardError(f"{self.path}: message index points at opcode {op} (offset {pos})")
                    return self._pread(length - 22, pos + 9 + 22)  # channel, sequence, log/publish time
            c -= 1
        return None

    def frames(self, episode: int, role: str, steps: Sequence[int]) -> list[tuple[bytes, str]]:
        """[(encoded bytes, 'jpeg'|'png')] of `role` at the given steps of one episode."""
        e = self.episodes[episode]
        role = self.role_for(role)
        if self._direct:
            out = []
            for t in steps:
                data = self._frame_direct(f"/obs/{role}", e.time_of(int(t), self.step_ns))
                if data is None:
                    raise ShardError(f"{self.path}: episode {episode} has no {role} frame at step {t}")
                img = CompressedImage()
                img.ParseFromString(data)
                out.append((img.data, img.format))
            return out
        want = {e.time_of(int(t), self.step_ns): i for i, t in enumerate(steps)}
        out: list[Any] = [None] * len(steps)
        times = sorted(want)
        # contiguous runs are read with one range query; far-apart steps with one query each
        runs, cur = [], [times[0]]
        for ts in times[1:]:
            if ts - cur[-1] <= 4 * self.step_ns:
                cur.append(ts)
            else:
                runs.append(cur)
                cur = [ts]
        runs.append(cur)
        for run in runs:
            for _, _, msg in self._r.iter_messages(topics=[f"/obs/{role}"], starting_at=run[0],
                                                   ending_before=run[-1] + 1):
                if msg.log_time in want:
                    img = CompressedImage()
                    img.ParseFromString(msg.data)
                    for i, t in enumerate(steps):
                        if e.time_of(int(t), self.step_ns) == msg.log_time:
                            out[i] = (img.data, img.format)
        missing = [int(steps[i]) for i, v in enumerate(out) if v is None]
        if missing:
            raise ShardError(f"{self.path}: episode {episode} has no {role} frame at steps {missing}")
        return out

    def read_episode(self, episode: int) -> StandardEpisode:
        e = self.episodes[episode]
        frames: dict[str, list] = {r: [None] * e.num_steps for r in self.roles}
        formats: dict[str, str] = {}
        proprio = []
        for _, ch, msg in self._r.iter_messages(starting_at=e.start_ns, ending_before=e.end_ns):
            t = (msg.log_time - e.start_ns) // self.step_ns
            if ch.topic == "/step":
                s = Step()
                s.ParseFromString(msg.data)
                if s.proprio:
                    proprio.append(np.asarray(s.proprio, np.float32))
            else:
                img = CompressedImage()
                img.ParseFromString(msg.data)
                frames[img.frame_id][t] = img.data
                formats[img.frame_id] = img.format
        return StandardEpisode(e.source, e.source_episode, e.instruction, self.actions(episode).copy(), frames,
                               formats, np.stack(proprio) if proprio else None, self.channel_order)


# ---- verify --------------------------------------------------------------------------------------
def verify_shard(path: str, *, decode: bool = True) -> dict[str, int]:
    """Reads every record of a shard (CRCs on) and checks it against its index; raises ShardError."""
    from dynin_jax.data.images import decode_image

    with open(path, "rb") as f:
        head = f.read(8)
        f.seek(-8, os.SEEK_END)
        tail = f.read(8)
    if head != b"\x89MCAP0\r\n" or tail != b"\x89MCAP0\r\n":
        raise ShardError(f"{path}: missing MCAP magic at the {'start' if head != tail else 'end'} (truncated?)")
    with ShardReader(path) as sh:
        low = sh.lowdim()
        starts = low["episode_starts"]
        if len(starts) != len(sh.episodes) + 1:
            raise ShardError(f"{path}: lowdim has {len(starts) - 1} episodes, index has {len(sh.episodes)}")
        counts = {"episodes": len(sh.episodes), "steps": 0, "images": 0}
        with open(path, "rb") as f:
            reader = make_reader(f, validate_crcs=True)
            for e in sh.episodes:
                seen = {r: 0 for r in sh.roles}
                steps = 0
                try:
                    msgs = list(reader.iter_messages(starting_at=e.start_ns, ending_before=e.end_ns))
                except Exception as exc:
                    raise ShardError(f"{path}: episode {e.episode} unreadable ({type(exc).__name__}: {exc})") from exc
                acts = sh.actions(e.episode)
                for _, ch, msg in msgs:
                    t = (msg.log_time - e.start_ns) // sh.step_ns
                    if ch.topic == "/step":
                        s = Step()
                        s.ParseFromString(msg.data)
                        if s.step != t or s.episode != e.episode:
                            raise ShardError(f"{path}: /step at episode {e.episode} t={t} says "
                                             f"episode {s.episode} step {s.step}")
                        if not np.array_equal(np.asarray(s.action, np.float32), acts[t]):
                            raise ShardError(f"{path}: /step action of episode {e.episode} t={t} differs "
                                             "from lowdim.npz")
                        steps += 1
                    else:
                        img = CompressedImage()
                        img.ParseFromString(msg.data)
                        if decode:
                            try:
                                decode_image(img.data)
                            except Exception as exc:
                                raise ShardError(f"{path}: episode {e.episode} {ch.topic} t={t} does not "
                                                 f"decode ({exc})") from exc
                        seen[img.frame_id] += 1
                if steps != e.num_steps or any(v != e.num_steps for v in seen.values()):
                    raise ShardError(f"{path}: episode {e.episode} index says {e.num_steps} steps, found "
                                     f"{steps} /step and {seen} frames")
                if len(acts) != e.num_steps:
                    raise ShardError(f"{path}: episode {e.episode}: lowdim has {len(acts)} actions")
                counts["steps"] += steps
                counts["images"] += sum(seen.values())
    return counts


def list_shards(directory: str) -> list[str]:
    return sorted(os.path.join(directory, f) for f in os.listdir(directory) if f.endswith(".mcap"))


def main(argv: Iterable[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m dynin_jax.data.mcap_shards",
                                description="Check MCAP episode shards end to end.")
    sub = p.add_subparsers(dest="cmd", required=True)
    v = sub.add_parser("verify", help="verify shards (files or directories)")
    v.add_argument("paths", nargs="+")
    v.add_argument("--no-decode", action="store_true", help="skip decoding every image")
    args = p.parse_args(list(argv) if argv is not None else None)
    bad = 0
    for target in args.paths:
        files = list_shards(target) if os.path.isdir(target) else [target]
        for path in files:
            try:
                c = verify_shard(path, decode=not args.no_decode)
                print(json.dumps({"shard": path, "ok": True, **c}))
            except ShardError as e:
                bad += 1
                print(json.dumps({"shard": path, "ok": False, "error": str(e)}))
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
