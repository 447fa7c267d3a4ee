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
                              pipeline (which reads actions without touching image chunks);
                              frame_crc32c uint32[N, R]: crc32c of each /obs/<role> message (R roles in
                              'roles' order); meta_crc32c uint32[]: crc32c of the two metadata records

Images are stored uncompressed (JPEG/PNG do not compress further); chunk_size bounds the bytes read
for one frame. Writers go to a temporary name and rename after `finish()`. Readers check what they
read (summary, chunk and attachment CRCs, per-frame checksums; shard_format.py) and are thread-safe;
shards written before the per-frame checksums still read (their chunks are CRC-checked instead).
`verify_shard` reads a shard end to end and reports every problem it finds.

    python -m dynin_jax.data.mcap_shards verify PATH... [--no-decode]    (files or directories)

Modules: shard_format.py (schemas, checksums, positional record reads), shard_writer.py,
shard_reader.py, shard_verify.py; this module is their public face and the CLI.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Iterable

from dynin_jax.data.cli import fail
from dynin_jax.data.shard_format import (DEFAULT_CHUNK, EPISODE_STRIDE_NS, FORMAT, IMAGE_SCHEMA, STEP_SCHEMA,
                                         EpisodeEntry, ShardError, Step)
from dynin_jax.data.shard_reader import ShardReader
from dynin_jax.data.shard_verify import ShardProblems, check_shard, verify_shard
from dynin_jax.data.shard_writer import ShardWriter

__all__ = ["DEFAULT_CHUNK", "EPISODE_STRIDE_NS", "FORMAT", "IMAGE_SCHEMA", "STEP_SCHEMA", "EpisodeEntry",
           "ShardError", "ShardProblems", "ShardReader", "ShardWriter", "Step", "check_shard", "list_shards",
           "verify_shard", "main"]


def list_shards(directory: str) -> list[str]:
    return sorted(os.path.join(directory, f) for f in os.listdir(directory) if f.endswith(".mcap"))


def main(argv: Iterable[str] | None = None) -> int:
    """One JSON line per shard; rc 0 all sound, 1 some damaged, 2 bad arguments (one-line error)."""
    p = argparse.ArgumentParser(prog="python -m dynin_jax.data.mcap_shards",
                                description="Check MCAP episode shards end to end.")
    sub = p.add_subparsers(dest="cmd", required=True)
    v = sub.add_parser("verify", help="verify shards (files or directories)")
    v.add_argument("paths", nargs="+")
    v.add_argument("--no-decode", action="store_true", help="skip decoding every image")
    args = p.parse_args(list(argv) if argv is not None else None)
    files = []
    for target in args.paths:
        if os.path.isdir(target):
            found = list_shards(target)
            if not found:
                fail(p, f"directory {target} holds no .mcap shards")
            files += found
        elif os.path.isfile(target):
            files.append(target)
        else:
            fail(p, f"{target} does not exist")
    bad = 0
    for path in files:
        counts, problems = check_shard(path, decode=not args.no_decode)
        bad += bool(problems)
        doc = {"shard": path, "ok": not problems, **counts}
        if problems:
            doc["problems"] = problems
        print(json.dumps(doc), flush=True)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
