"""ShardReader: random access into one `dynin-mcap-v1` shard (layout: mcap_shards.py), from any thread.

Every read after opening is an `os.pread` (no shared file position) and the caches (low-dim arrays,
message indexes, checked chunks) are filled under a lock, so one reader serves any number of threads.
Everything returned is checked first (checks: shard_format.py); a failed check raises ShardError naming
the shard, episode, camera and step. Shards written before per-frame checksums existed still read: a
frame read alone is then trusted only after its whole chunk passed the chunk CRC (once per chunk and
reader), which costs one chunk read per chunk; re-converting such shards makes single-frame reads cheap.
"""

from __future__ import annotations

import bisect
import io
import json
import os
import struct
import threading
import zipfile
from typing import Any, Sequence

import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from google.protobuf.message import DecodeError
from mcap.reader import make_reader

from dynin_jax.data import images as image_codec
from dynin_jax.data.shard_format import (EPISODE_STRIDE_NS, FORMAT, FRAME_CRC, MESSAGE_HEADER, META_CRC,
                                         OP_MESSAGE, OP_MESSAGE_INDEX, EpisodeEntry, ShardError, Step,
                                         check_footer, chunk_records_offset, frame_checksum, iter_messages,
                                         meta_checksum, pread_exact, read_attachment, read_chunk)
from dynin_jax.data.transforms import StandardEpisode

LOWDIM = "lowdim.npz"


class ShardReader:
    """The episode index (from the summary), low-dim arrays and frames of one shard."""

    def __init__(self, path: str):
        if not os.path.isfile(path):
            raise ShardError(f"shard {path} does not exist")
        self.path = path
        self._f = open(path, "rb")
        try:
            self._open()
        except BaseException:
            self._f.close()
            raise

    def _open(self) -> None:
        path, fd = self.path, self._f.fileno()
        check_footer(fd, path)
        try:  # the mcap reader seeks a shared file object: used here only, before anyone else sees self
            r = make_reader(self._f)
            summary = r.get_summary()
            meta = {m.name: m.metadata for m in r.iter_metadata()}
        except Exception as e:  # noqa: BLE001 - any parse failure of a foreign or damaged file
            raise ShardError(f"{path} is not a readable MCAP file ({type(e).__name__}: {e})") from e
        if "shard" not in meta or "episode_index" not in meta:
            raise ShardError(f"{path}: no 'shard'/'episode_index' metadata: not a {FORMAT} shard")
        m = meta["shard"]
        if m.get("format") != FORMAT:
            raise ShardError(f"{path}: format {m.get('format')!r}, expected {FORMAT!r}")
        self.meta, self._index_meta = m, meta["episode_index"]
        try:
            self.source = m["source"]
            self.step_ns = int(m["step_ns"])
            self.roles = tuple(json.loads(m["roles"]))
            self.channel_order = m.get("channel_order", "rgb")
            self.episodes = [EpisodeEntry(**d) for d in json.loads(self._index_meta["episodes"])]
        except (KeyError, TypeError, ValueError) as e:
            raise ShardError(f"{path}: shard metadata or episode index is damaged ({type(e).__name__}: {e})") from e
        for i, e in enumerate(self.episodes):
            if (e.episode, e.start_ns, e.end_ns) != (i, i * EPISODE_STRIDE_NS,
                                                     i * EPISODE_STRIDE_NS + e.num_steps * self.step_ns):
                raise ShardError(f"{path}: episode index entry {i} is inconsistent ({e})")
        self._attachments = {a.name: a for a in summary.attachment_indexes}
        chunks = sorted(summary.chunk_indexes, key=lambda c: c.message_start_time)
        self._chunks = chunks
        self._chunk_start = [c.message_start_time for c in chunks]
        self._chunk_end = [c.message_end_time for c in chunks]
        self._channel = {ch.topic: cid for cid, ch in summary.channels.items()}
        missing = [t for t in [f"/obs/{r}" for r in self.roles] + ["/step"] if t not in self._channel]
        if missing and self.episodes:
            raise ShardError(f"{path}: no channel for {missing}")
        self._lock = threading.Lock()
        self._lowdim: dict[str, np.ndarray] | None = None
        self._msg_index: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
        self._checked_chunks: set[int] = set()

    def close(self) -> None:
        self._f.close()

    def __del__(self):  # evicted readers may still be in use by another thread: close when the last one drops it
        f = getattr(self, "_f", None)
        if f is not None:
            f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __getstate__(self):  # readers travel into Grain workers by path
        return {"path": self.path}

    def __setstate__(self, state):
        self.__init__(state["path"])

    # ---- low-dim arrays --------------------------------------------------------------------------
    def lowdim(self) -> dict[str, np.ndarray]:
        """actions float32[N, 7], episode_starts int64[E + 1], proprio float32[N, p] (if any),
        frame_crc32c uint32[N, R] (shards written since per-frame checksums), meta_crc32c uint32[]."""
        low = self._lowdim
        if low is None:
            with self._lock:
                if self._lowdim is None:
                    self._lowdim = self._load_lowdim()
                low = self._lowdim
        return low

    def _load_lowdim(self) -> dict[str, np.ndarray]:
        path = self.path
        ai = self._attachments.get(LOWDIM)
        if ai is None:
            raise ShardError(f"{path}: attachment {LOWDIM} is missing")
        data = read_attachment(self._f.fileno(), ai.offset, ai.length, path, LOWDIM)
        try:
            with np.load(io.BytesIO(data), allow_pickle=False) as z:
                low = {k: z[k] for k in z.files}
        except (ValueError, OSError, EOFError, zipfile.BadZipFile) as e:
            raise ShardError(f"{path}: attachment {LOWDIM} does not load ({type(e).__name__}: {e})") from e
        starts = low.get("episode_starts")
        lengths = [e.num_steps for e in self.episodes]
        if starts is None or "actions" not in low:
            raise ShardError(f"{path}: {LOWDIM} lacks actions/episode_starts (has {sorted(low)})")
        if len(starts) != len(lengths) + 1 or starts[0] != 0 or not np.array_equal(np.diff(starts), lengths):
            raise ShardError(f"{path}: {LOWDIM} episode_starts disagree with the episode index "
                             f"({len(starts) - 1} episodes in {LOWDIM}, {len(lengths)} in the index)")
        n = int(starts[-1])
        if low["actions"].shape != (n, 7):
            raise ShardError(f"{path}: {LOWDIM} actions have shape {low['actions'].shape}, expected ({n}, 7)")
        if "proprio" in low and len(low["proprio"]) != n:
            raise ShardError(f"{path}: {LOWDIM} proprio has {len(low['proprio'])} rows, expected {n}")
        if FRAME_CRC in low and low[FRAME_CRC].shape != (n, len(self.roles)):
            raise ShardError(f"{path}: {LOWDIM} {FRAME_CRC} has shape {low[FRAME_CRC].shape}, expected "
                             f"({n}, {len(self.roles)})")
        if META_CRC in low and int(low[META_CRC]) != meta_checksum(self.meta, self._index_meta):
            raise ShardError(f"{path}: the shard metadata / episode index fails its checksum (damaged); "
                             "re-convert the shard")
        return low

    def actions(self, episode: int) -> np.ndarray:
        """float32[T, 7] standardized actions of one episode (from the low-dim attachment)."""
        low = self.lowdim()
        s = low["episode_starts"]
        return low["actions"][s[episode]:s[episode + 1]]

    def proprio(self, episode: int) -> np.ndarray | None:
        """float32[num_steps, p] proprioception of one episode, or None where the shard stores none."""
        low = self.lowdim()
        if "proprio" not in low:
            return None
        s = low["episode_starts"]
        return low["proprio"][s[episode]:s[episode + 1]]

    # ---- frames ----------------------------------------------------------------------------------
    def role_for(self, role: str) -> str:
        """`role`, or the wrist view for sources that have no such camera (nyu_door, gnm)."""
        if role in self.roles:
            return role
        for alt in ("primary", "wrist", "secondary"):
            if alt in self.roles:
                return alt
        raise ShardError(f"{self.path}: no camera for role {role!r} (has {self.roles})")

    def _message_index(self, chunk: int, channel: int) -> tuple[np.ndarray, np.ndarray]:
        key = (chunk, channel)
        got = self._msg_index.get(key)
        if got is None:
            ci = self._chunks[chunk]
            if channel not in ci.message_index_offsets:
                got = (np.zeros(0, np.int64), np.zeros(0, np.int64))
            else:
                pos = ci.message_index_offsets[channel]
                op, length = struct.unpack("<BQ", pread_exact(self._f.fileno(), 9, pos, self.path))
                if op != OP_MESSAGE_INDEX or length < 6 or (length - 6) % 16:
                    raise ShardError(f"{self.path}: no message index record at offset {pos}")
                body = pread_exact(self._f.fileno(), length, pos + 9, self.path)
                pairs = np.frombuffer(body, "<u8", offset=6).reshape(-1, 2)
                got = (pairs[:, 0].astype(np.int64), pairs[:, 1].astype(np.int64))
            with self._lock:
                self._msg_index[key] = got
        return got

    def _chunk_data(self, c: int, where) -> bytes:
        """Uncompressed records of chunk c after its CRC check."""
        data, ok = read_chunk(self._f.fileno(), self._chunks[c], self.path)
        if ok is False:
            raise ShardError(f"{self.path}: {_say(where)}: chunk {c} (offset {self._chunks[c].chunk_start_offset}) "
                             "fails its CRC (damaged bytes); re-convert the shard")
        if ok is None and FRAME_CRC not in self.lowdim():
            raise ShardError(f"{self.path}: no checksums at all (neither per-frame nor chunk CRCs): cannot tell "
                             "damaged frames; re-convert the shard")
        return data

    def _find(self, channel: int, ts: int) -> tuple[int, int] | None:
        """(chunk, offset of the message record in its records) of `channel` at log time ts."""
        c = bisect.bisect_right(self._chunk_start, ts) - 1
        while c >= 0 and self._chunk_start[c] <= ts:  # chunks of one episode are disjoint in time
            if ts <= self._chunk_end[c]:
                times, offs = self._message_index(c, channel)
                i = int(times.searchsorted(ts))
                if i < len(times) and times[i] == ts:
                    return c, int(offs[i])
            c -= 1
        return None

    def _payload(self, channel: int, ts: int, where, checksummed: bool) -> bytes:
        """Payload of the `channel` message at log time ts; where: str or (episode, role, step)."""
        found = self._find(channel, ts)
        if found is None:
            raise ShardError(f"{self.path}: {_say(where)}: no such message in the shard")
        c, off = found
        ci = self._chunks[c]
        if ci.compression:
            rec = self._chunk_data(c, where)[off:]
            if len(rec) < 9:
                raise ShardError(f"{self.path}: {_say(where)}: message offset {off} outside chunk {c}")
            op, length = struct.unpack_from("<BQ", rec, 0)
            body = rec[9:9 + length]
        else:
            if not checksummed and c not in self._checked_chunks:
                self._chunk_data(c, where)  # older shard: trust the frame once its chunk passed the CRC
                with self._lock:
                    self._checked_chunks.add(c)
            pos = chunk_records_offset(ci) + off
            op, length = struct.unpack("<BQ", pread_exact(self._f.fileno(), 9, pos, self.path))
            body = pread_exact(self._f.fileno(), length, pos + 9, self.path) if op == OP_MESSAGE else b""
        if op != OP_MESSAGE or len(body) < MESSAGE_HEADER or len(body) != length:
            raise ShardError(f"{self.path}: {_say(where)}: message index points at opcode {op} (chunk {c})")
        got_channel, _, log_time, _ = struct.unpack_from("<HIQQ", body, 0)
        if got_channel != channel or log_time != ts:
            raise ShardError(f"{self.path}: {_say(where)}: message index points at channel {got_channel} time "
                             f"{log_time}, expected channel {channel} time {ts} (damaged index)")
        return body[MESSAGE_HEADER:]

    def _frame(self, payload: bytes, want: int | None, where) -> tuple[bytes, str]:
        """(image bytes, format) of a frame payload whose crc32c must be `want` (None: no checksum)."""
        if want is not None and frame_checksum(payload) != want:
            raise ShardError(f"{self.path}: {_say(where)}: frame bytes fail their crc32c checksum (damaged); "
                             "re-convert the shard")
        img = CompressedImage()
        try:
            img.ParseFromString(payload)
        except DecodeError as e:
            raise ShardError(f"{self.path}: {_say(where)}: frame message does not parse ({e})") from e
        return img.data, img.format

    def _crc_column(self, episode: int, role: str) -> tuple[np.ndarray | None, int, int]:
        low = self.lowdim()
        return low.get(FRAME_CRC), int(low["episode_starts"][episode]), self.roles.index(role)

    def frames(self, episode: int, role: str, steps: Sequence[int]) -> list[tuple[bytes, str]]:
        """[(encoded bytes, 'jpeg'|'png')] of `role` at the given steps of one episode (checked)."""
        e = self.episodes[episode]
        role = self.role_for(role)
        channel = self._channel[f"/obs/{role}"]
        crcs, base, col = self._crc_column(episode, role)
        out = []
        for t in steps:
            t = int(t)
            where = (episode, role, t)
            if not 0 <= t < e.num_steps:
                raise ShardError(f"{self.path}: {_say(where)}: the episode has {e.num_steps} steps")
            payload = self._payload(channel, e.time_of(t, self.step_ns), where, crcs is not None)
            out.append(self._frame(payload, None if crcs is None else int(crcs[base + t, col]), where))
        return out

    def images(self, episode: int, role: str, steps: Sequence[int], *,
               min_size: tuple[int, int] | None = None) -> list[np.ndarray]:
        """uint8[H, W, 3] RGB frames (BGR sources flipped) of `role` at the given steps; `min_size` as in
        images.decode_image. A frame that does not decode raises ShardError naming it."""
        role = self.role_for(role)
        out = []
        for t, (data, _) in zip(steps, self.frames(episode, role, steps)):
            try:
                img = image_codec.decode_image(data, min_size=min_size)
            except (ValueError, OSError, SyntaxError) as e:  # simplejpeg: ValueError; Pillow: OSError
                raise ShardError(f"{self.path}: episode {episode} {role} frame at step {int(t)} does not decode "
                                 f"({type(e).__name__}: {e})") from e
            out.append(img[..., ::-1] if self.channel_order == "bgr" else img)
        return out

    def _episode_chunks(self, e: EpisodeEntry) -> list[int]:
        return [c for c in range(len(self._chunks))
                if self._chunk_start[c] < e.end_ns and self._chunk_end[c] >= e.start_ns]

    def read_episode(self, episode: int) -> StandardEpisode:
        """One whole episode, read chunk by chunk (chunk CRCs and frame checksums checked)."""
        e = self.episodes[episode]
        T = e.num_steps
        roles = {self._channel[f"/obs/{r}"]: r for r in self.roles}
        step_channel = self._channel.get("/step")
        frames: dict[str, list[Any]] = {r: [None] * T for r in self.roles}
        formats: dict[str, str] = {}
        proprio: list[Any] = [None] * T
        for c in self._episode_chunks(e):
            for channel, ts, payload in iter_messages(self._chunk_data(c, f"episode {episode}"), self.path):
                if not e.start_ns <= ts < e.end_ns:
                    continue
                t, rem = divmod(ts - e.start_ns, self.step_ns)
                if rem:
                    raise ShardError(f"{self.path}: episode {episode}: message at log time {ts} is between steps")
                if channel == step_channel:
                    s = Step()
                    try:
                        s.ParseFromString(payload)
                    except DecodeError as exc:
                        raise ShardError(f"{self.path}: episode {episode} /step at step {t} does not parse") from exc
                    proprio[t] = np.asarray(s.proprio, np.float32) if s.proprio else None
                elif channel in roles:
                    r = roles[channel]
                    crcs, base, col = self._crc_column(episode, r)
                    frames[r][t], formats[r] = self._frame(payload, None if crcs is None else int(crcs[base + t, col]),
                                                           (episode, r, t))
        for r, v in frames.items():
            missing = [t for t, x in enumerate(v) if x is None]
            if missing:
                raise ShardError(f"{self.path}: episode {episode} has no {r} frame at steps {missing}")
        have = [p is not None for p in proprio]
        if any(have) and not all(have):
            raise ShardError(f"{self.path}: episode {episode}: /step proprio missing at steps "
                             f"{[t for t, h in enumerate(have) if not h]}")
        return StandardEpisode(e.source, e.source_episode, e.instruction, self.actions(episode).copy(), frames,
                               formats, np.stack(proprio) if all(have) and T else None, self.channel_order)


def _say(where) -> str:
    """A read's place: a string, or (episode, role, step) of a frame."""
    if isinstance(where, tuple):
        return f"episode {where[0]} {where[1]} frame at step {where[2]}"
    return where
