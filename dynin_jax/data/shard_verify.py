"""End-to-end check of one shard: every chunk (CRC), every frame (checksum, decodes), /step against
lowdim.npz, counts against the episode index. Problems are collected, not raised one at a time, so one
run reports everything wrong with a shard (a bad attachment does not stop the frame checks)."""

from __future__ import annotations

import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from google.protobuf.message import DecodeError

from dynin_jax.data.images import decode_image
from dynin_jax.data.shard_format import EPISODE_STRIDE_NS, FRAME_CRC, ShardError, Step, frame_checksum, \
    iter_messages, read_chunk
from dynin_jax.data.shard_reader import ShardReader

MAX_LISTED = 8  # problems spelled out in the ShardError message (all are in .problems)


class ShardProblems(ShardError):
    """Everything wrong with one shard: `problems` lists each as one line."""

    def __init__(self, path: str, problems: list[str]):
        self.path, self.problems = path, list(problems)
        more = f"; and {len(problems) - MAX_LISTED} more" if len(problems) > MAX_LISTED else ""
        super().__init__(f"{path}: {len(problems)} problem(s): " + "; ".join(problems[:MAX_LISTED]) + more)


def check_shard(path: str, *, decode: bool = True) -> tuple[dict[str, int], list[str]]:
    """(counts {'episodes', 'steps', 'images'}, problems) of one shard; no exception for bad data."""
    try:
        sh = ShardReader(path)  # both magics, summary CRC, metadata
    except ShardError as e:
        return {}, [_local(e, path)]
    with sh:
        return _check(sh, decode)


def verify_shard(path: str, *, decode: bool = True) -> dict[str, int]:
    """Counts of a sound shard; raises ShardProblems (a ShardError) listing everything wrong."""
    counts, problems = check_shard(path, decode=decode)
    if problems:
        raise ShardProblems(path, problems)
    return counts


def _check(sh: ShardReader, decode: bool) -> tuple[dict[str, int], list[str]]:
    path, problems = sh.path, []
    try:
        low = sh.lowdim()
    except ShardError as e:
        problems.append(_local(e, path))
        low = None
    crcs = low.get(FRAME_CRC) if low is not None else None
    starts = low["episode_starts"] if low is not None else None
    topics = {cid: t for t, cid in sh._channel.items()}
    got_step = [np.zeros(e.num_steps, bool) for e in sh.episodes]
    got_frame = {r: [np.zeros(e.num_steps, bool) for e in sh.episodes] for r in sh.roles}

    def message(channel: int, ts: int, payload: bytes) -> None:
        e, rel = divmod(ts, EPISODE_STRIDE_NS)
        t, rem = divmod(rel, sh.step_ns)
        topic = topics.get(channel, f"channel {channel}")
        if e >= len(sh.episodes) or t >= sh.episodes[e].num_steps or rem:
            problems.append(f"{topic} message at log time {ts} lies outside every episode's steps")
            return
        where = f"episode {e} {topic} step {t}"
        if topic == "/step":
            s = Step()
            try:
                s.ParseFromString(payload)
            except DecodeError:
                problems.append(f"{where}: does not parse")
                return
            if (s.step, s.episode) != (t, e):
                problems.append(f"{where}: says episode {s.episode} step {s.step}")
            if low is not None and not np.array_equal(np.asarray(s.action, np.float32),
                                                      low["actions"][starts[e] + t]):
                problems.append(f"{where}: action differs from lowdim.npz")
            got_step[e][t] = True
            return
        role = topic[len("/obs/"):]
        if role not in got_frame:
            problems.append(f"{where}: topic of no camera role in {sh.roles}")
            return
        got_frame[role][e][t] = True
        if crcs is not None and frame_checksum(payload) != int(crcs[starts[e] + t, sh.roles.index(role)]):
            problems.append(f"{where}: frame bytes fail their crc32c checksum (damaged)")
            return
        img = CompressedImage()
        try:
            img.ParseFromString(payload)
        except DecodeError:
            problems.append(f"{where}: frame message does not parse")
            return
        if decode:
            try:
                decode_image(img.data)
            except (ValueError, OSError, SyntaxError) as exc:
                problems.append(f"{where}: frame does not decode ({type(exc).__name__}: {exc})")

    for c, ci in enumerate(sh._chunks):
        first = ci.message_start_time // EPISODE_STRIDE_NS
        try:
            data, ok = read_chunk(sh._f.fileno(), ci, path)
        except ShardError as e:
            problems.append(f"chunk {c} (episode {first}): {_local(e, path)}")
            continue
        if ok is False:
            problems.append(f"chunk {c} (episode {first}, offset {ci.chunk_start_offset}) fails its CRC "
                            "(damaged bytes)")
        elif ok is None and crcs is None:
            problems.append(f"chunk {c} (episode {first}) has no CRC and the shard no frame checksums")
        try:
            for channel, ts, payload in iter_messages(data, path):
                message(channel, ts, payload)
        except ShardError as e:
            problems.append(f"chunk {c} (episode {first}): {_local(e, path)}")
    for e, entry in enumerate(sh.episodes):
        have = {"/step": got_step[e], **{f"/obs/{r}": got_frame[r][e] for r in sh.roles}}
        lacking = {topic: int((~v).sum()) for topic, v in have.items() if not v.all()}
        if lacking:
            problems.append(f"episode {e}: index says {entry.num_steps} steps; missing messages {lacking}")
    counts = {"episodes": len(sh.episodes), "steps": int(sum(v.sum() for v in got_step)),
              "images": int(sum(v.sum() for r in sh.roles for v in got_frame[r]))}
    return counts, problems


def _local(err: ShardError, path: str) -> str:
    """The error without its leading shard path (the report names the shard once)."""
    return str(err).removeprefix(f"{path}: ")
