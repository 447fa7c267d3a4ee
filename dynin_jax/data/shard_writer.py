"""ShardWriter: StandardEpisodes of one source -> one `dynin-mcap-v1` shard (layout: mcap_shards.py)."""

from __future__ import annotations

import dataclasses
import io
import json
import os
from typing import Sequence

import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from google.protobuf import timestamp_pb2
from mcap.writer import CompressionType, Writer

from dynin_jax.data.shard_format import (DEFAULT_CHUNK, EPISODE_STRIDE_NS, FORMAT, FRAME_CRC, IMAGE_SCHEMA,
                                         IMAGE_SCHEMA_DATA, META_CRC, STEP_SCHEMA, STEP_SCHEMA_DATA, EpisodeEntry,
                                         ShardError, Step, frame_checksum, meta_checksum)
from dynin_jax.data.transforms import StandardEpisode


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
        img = self._w.register_schema(IMAGE_SCHEMA, "protobuf", IMAGE_SCHEMA_DATA)
        step = self._w.register_schema(STEP_SCHEMA, "protobuf", STEP_SCHEMA_DATA)
        self._chan = {r: self._w.register_channel(f"/obs/{r}", "protobuf", img, {"role": r}) for r in self.roles}
        self._chan["/step"] = self._w.register_channel("/step", "protobuf", step)
        self.entries: list[EpisodeEntry] = []
        self._actions: list[np.ndarray] = []
        self._proprio: list[np.ndarray] = []
        self._crcs: list[np.ndarray] = []  # uint32[T, R] per episode
        self._closed = False

    def _check(self, ep: StandardEpisode) -> None:
        T = ep.num_steps
        where = f"{self.path}: episode {ep.episode_id}"
        if T * self.step_ns >= EPISODE_STRIDE_NS:
            raise ShardError(f"{where} has {T} steps at {self.hz} Hz, longer than the "
                             f"{EPISODE_STRIDE_NS / 1e9:.0f} s episode slot")
        missing = [r for r in self.roles if r not in ep.frames]
        if missing:
            raise ShardError(f"{where} lacks cameras {missing}")
        for r in self.roles:
            if len(ep.frames[r]) != T:
                raise ShardError(f"{where}: camera {r} has {len(ep.frames[r])} frames for {T} steps")
        if ep.proprio is not None and len(ep.proprio) != T:
            raise ShardError(f"{where}: proprio has {len(ep.proprio)} rows for {T} steps")
        if (ep.proprio is not None) != bool(self._proprio) and self.entries:
            raise ShardError(f"{where}: proprio present in some episodes of the shard and not in others")

    def add(self, ep: StandardEpisode) -> EpisodeEntry:
        self._check(ep)
        T = ep.num_steps
        e = len(self.entries)
        start = e * EPISODE_STRIDE_NS
        crcs = np.zeros((T, len(self.roles)), np.uint32)
        for t in range(T):
            ts = start + t * self.step_ns
            stamp = timestamp_pb2.Timestamp(seconds=ts // 1_000_000_000, nanos=ts % 1_000_000_000)
            for j, r in enumerate(self.roles):
                payload = CompressedImage(timestamp=stamp, frame_id=r, data=ep.frames[r][t],
                                          format=ep.formats[r]).SerializeToString()
                crcs[t, j] = frame_checksum(payload)
                self._w.add_message(self._chan[r], log_time=ts, publish_time=ts, data=payload, sequence=t)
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
        self._crcs.append(crcs)
        if ep.proprio is not None:
            self._proprio.append(ep.proprio.astype(np.float32))
        return entry

    def close(self) -> str:
        if self._closed:
            return self.path
        try:
            self._finish()
        except BaseException:
            self.abort()
            raise
        os.replace(self._tmp, self.path)
        self._closed = True
        return self.path

    def _finish(self) -> None:
        lengths = [e.num_steps for e in self.entries]
        meta = {"source": self.source, "format": FORMAT, "hz": repr(self.hz), "step_ns": str(self.step_ns),
                "roles": json.dumps(self.roles), "channel_order": self.channel_order,
                "num_episodes": str(len(self.entries)), "num_steps": str(sum(lengths)),
                **{k: v if isinstance(v, str) else json.dumps(v) for k, v in self.extra.items()}}
        index = {"episodes": json.dumps([dataclasses.asdict(e) for e in self.entries])}
        R = len(self.roles)
        arrays = {"actions": np.concatenate(self._actions) if self._actions else np.zeros((0, 7), np.float32),
                  "episode_starts": np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64),
                  FRAME_CRC: np.concatenate(self._crcs) if self._crcs else np.zeros((0, R), np.uint32),
                  META_CRC: np.uint32(meta_checksum(meta, index))}
        if self._proprio:
            arrays["proprio"] = np.concatenate(self._proprio)
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        self._w.add_attachment(0, 0, "lowdim.npz", "application/x-npz", buf.getvalue())
        self._w.add_metadata("shard", meta)
        self._w.add_metadata("episode_index", index)
        self._w.finish()
        self._f.close()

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
