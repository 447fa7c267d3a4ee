"""Convert one RLDS source into standardized MCAP shards, statistics and a manifest.

    python -m dynin_jax.data.convert --rlds DIR --source NAME --out DIR [--split train] [--skip-corrupt]

Writes `OUT/NAME/NAME-<split>-<i>.mcap` (one per RLDS shard), `OUT/NAME/manifest.json` and
`OUT/NAME/stats.json`. Every RLDS shard must give the episode count dataset_info.json lists for it
(`shardLengths`): an empty, truncated or foreign file stops the conversion with an error naming it, and
no shard is written for it. Resumable per shard: a finished shard (renamed from its temporary name only
after `finish()`) is kept only if it records a complete read of its RLDS shard (shards that lost
records to --skip-corrupt, or whose completeness is unknown and count falls short, are converted
again). Episodes with fewer than two steps or no instruction are dropped and counted (octo/openvla drop
them too). Bad arguments and bad input data end with one line `prog: error: ...` and rc 2.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Iterable

from dynin_jax.data.cli import fail
from dynin_jax.data.mcap_shards import DEFAULT_CHUNK, ShardError, ShardReader, ShardWriter
from dynin_jax.data.rlds import RLDSDataset, RLDSError
from dynin_jax.data.stats import compute_shard_dir_stats, write_stats
from dynin_jax.data.tfrecord import SkipReport, TFRecordError
from dynin_jax.data.transforms import REGISTRY_PATH, TransformError, load_registry, standardize
from dynin_jax.io.files import atomic_json
from dynin_jax.io.names import did_you_mean

MANIFEST = "manifest.json"


class ConvertError(ValueError):
    """A conversion that cannot go on: unknown source, or an RLDS shard whose count is not dataset_info's."""


INPUT_ERRORS = (ConvertError, RLDSError, TFRecordError, TransformError, ShardError)


def _shard_done(path: str, expected: int | None) -> dict | None:
    """Manifest entry of a finished shard that holds a complete read of its RLDS shard, else None."""
    if not os.path.exists(path):
        return None
    try:
        with ShardReader(path) as sh:
            meta = sh.meta
            steps = [e.num_steps for e in sh.episodes]
    except ShardError:
        return None
    # older shards did not record the read count: only a full count proves they are complete
    read = int(meta["rlds_episodes_read"]) if "rlds_episodes_read" in meta else len(steps)
    if int(meta.get("rlds_records_skipped", "0")) or (read != expected if expected is not None else read == 0):
        return None
    return {"file": os.path.basename(path), "episodes": len(steps), "episode_steps": steps, "steps": sum(steps),
            "transitions": sum(t - 1 for t in steps), "rlds_episodes": read}


def source_spec(source: str, registry: str = REGISTRY_PATH):
    """The registry entry of `source` (ConvertError with a 'did you mean' for unknown or 7-D-less ones)."""
    specs = load_registry(registry)
    if source not in specs:
        hint = did_you_mean(source, specs, cutoff=0.6) or f" ({len(specs)} sources; see {registry})"
        raise ConvertError(f"--source {source!r} is not in the registry{hint}")
    spec = specs[source]
    if not spec.trainable:
        raise ConvertError(f"source {source!r} has action_space={spec.action_space!r}: no 7-D mapping")
    return spec


def convert_source(rlds_dir: str, source: str, out_root: str, *, split: str = "train",
                   registry: str = REGISTRY_PATH, skip_corrupt: bool = False, chunk_size: int = DEFAULT_CHUNK,
                   progress: bool = True) -> dict:
    """Converts every shard of `split`; returns the manifest (also written to OUT/NAME/manifest.json)."""
    spec = source_spec(source, registry)
    ds = RLDSDataset.open(rlds_dir)
    paths = ds.shard_paths(split)
    lengths = ds.splits[split].shard_lengths
    if lengths and len(lengths) != len(paths):
        raise ConvertError(f"{ds.directory}: dataset_info.json lists {len(lengths)} shard lengths for "
                           f"{len(paths)} files of split {split!r}")
    out_dir = os.path.join(out_root, source)
    os.makedirs(out_dir, exist_ok=True)
    roles = [r for r, k in spec.cameras.items() if k]
    keys = [k for k in spec.needed_keys() if k in ds.features]
    total = ds.splits[split].num_episodes or None
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=total, desc=source[:40], unit="ep", dynamic_ncols=True, file=sys.stderr)
    shards, counts = [], {"dropped_short": 0, "dropped_unlabeled": 0, "gripper_clipped": 0}
    skip = SkipReport() if skip_corrupt else None
    try:
        for i, rlds_path in enumerate(paths):
            target = os.path.join(out_dir, f"{source}-{split}-{i:05d}.mcap")
            expected = lengths[i] if lengths else None
            done = _shard_done(target, expected)
            if done is not None:  # resume: finished, complete shards are kept
                shards.append({**done, "rlds_shard": os.path.basename(rlds_path), "resumed": True})
                if bar is not None:
                    bar.update(expected or 0)
                continue
            shards.append(_convert_shard(ds, rlds_path, i, expected, target, spec, roles, keys, split, chunk_size,
                                         counts, skip, bar))
            atomic_json(os.path.join(out_dir, MANIFEST), _manifest(source, rlds_dir, split, spec, shards, counts,
                                                                   skip, complete=False), indent=1)
    finally:
        if bar is not None:
            bar.close()
    manifest = _manifest(source, rlds_dir, split, spec, shards, counts, skip, complete=True)
    if sum(s["episodes"] for s in shards):
        write_stats(out_dir, compute_shard_dir_stats(out_dir, source))
    atomic_json(os.path.join(out_dir, MANIFEST), manifest, indent=1)
    return manifest


def _convert_shard(ds, rlds_path, i, expected, target, spec, roles, keys, split, chunk_size, counts, skip, bar):
    """One RLDS shard -> one MCAP shard; raises ConvertError (and writes nothing) on a count mismatch."""
    skipped_before = skip.total if skip is not None else 0
    read = 0
    with ShardWriter(target, source=spec.name, hz=spec.hz, roles=roles, channel_order=spec.channel_order,
                     chunk_size=chunk_size, extra={"rlds_shard": os.path.basename(rlds_path), "split": split}) as w:
        for raw in ds.iter_shard(rlds_path, shard_index=i, skip=skip, keys=keys):
            read += 1
            if bar is not None:
                bar.update(1)
            if raw.num_steps < 2:
                counts["dropped_short"] += 1
                continue
            ep = standardize(raw, spec)
            if ep.num_steps < 2:
                counts["dropped_short"] += 1
                continue
            if not ep.instruction:
                counts["dropped_unlabeled"] += 1
                continue
            counts["gripper_clipped"] += ep.gripper_clipped
            w.add(ep)
        skipped = (skip.total - skipped_before) if skip is not None else 0
        where = f"{rlds_path}: {read} episode(s) read"
        if expected is None and read == 0 and not skipped:
            raise ConvertError(f"{where}: the file is empty (dataset_info.json gives no shard lengths)")
        if expected is not None and read != expected and not (skipped and read < expected):
            raise ConvertError(f"{where}, dataset_info.json says {expected} (shardLengths[{i}]): the file is "
                               "empty, truncated or not this split's; fix or re-download it")
        w.extra.update(rlds_episodes_read=read, rlds_episodes_expected=expected, rlds_records_skipped=skipped)
    done = {"file": os.path.basename(target), "rlds_shard": os.path.basename(rlds_path), "rlds_episodes": read,
            "rlds_episodes_expected": expected, "rlds_records_skipped": skipped}
    with ShardReader(target) as sh:
        steps = [e.num_steps for e in sh.episodes]
    return {**done, "episodes": len(steps), "episode_steps": steps, "steps": sum(steps),
            "transitions": sum(t - 1 for t in steps)}


def _manifest(source, rlds_dir, split, spec, shards, counts, skip, complete):
    return {"source": source, "format": "dynin-mcap-v1", "complete": complete,
            "rlds": os.path.abspath(rlds_dir), "split": split, "hz": spec.hz,
            "cameras": {r: k for r, k in spec.cameras.items() if k}, "filters": list(spec.filters),
            "num_episodes": sum(s["episodes"] for s in shards), "num_steps": sum(s["steps"] for s in shards),
            "num_transitions": sum(s["transitions"] for s in shards), "shards": shards,
            "short_shards": [s["file"] for s in shards if s.get("rlds_records_skipped")],
            "conversion": {**counts, "corrupt_records_skipped": skip.total if skip else 0,
                           "corrupt_errors": [str(e) for e in (skip.errors[:20] if skip else [])]}}


def main(argv: Iterable[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m dynin_jax.data.convert", description=__doc__.split("\n\n")[0])
    p.add_argument("--rlds", required=True, help="RLDS dataset directory (or its parent with version dirs)")
    p.add_argument("--source", required=True, help="registry name of the source (data/oxe_registry.json)")
    p.add_argument("--out", required=True, help="output root; shards go to OUT/SOURCE/")
    p.add_argument("--split", default="train")
    p.add_argument("--registry", default=REGISTRY_PATH)
    p.add_argument("--skip-corrupt", action="store_true", help="skip and count corrupt records instead of failing")
    p.add_argument("--chunk-size", type=int, default=DEFAULT_CHUNK)
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(list(argv) if argv is not None else None)
    if not os.path.isfile(a.registry):
        fail(p, f"--registry {a.registry} does not exist")
    if a.chunk_size < 1:
        fail(p, f"--chunk-size must be >= 1 byte, got {a.chunk_size}")
    try:
        source_spec(a.source, a.registry)  # before any output exists
        RLDSDataset.open(a.rlds).shard_paths(a.split)
        m = convert_source(a.rlds, a.source, a.out, split=a.split, registry=a.registry,
                           skip_corrupt=a.skip_corrupt, chunk_size=a.chunk_size, progress=not a.no_progress)
    except TFRecordError as e:
        fail(p, f"{e} (--skip-corrupt skips and counts such records)")
    except INPUT_ERRORS as e:
        fail(p, str(e))
    print(json.dumps({k: m[k] for k in ("source", "num_episodes", "num_transitions", "short_shards",
                                        "conversion")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
