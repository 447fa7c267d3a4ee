"""Convert one RLDS source into standardized MCAP shards, statistics and a manifest.

    python -m dynin_jax.data.convert --rlds DIR --source NAME --out DIR [--split train] [--skip-corrupt]

Writes `OUT/NAME/NAME-<split>-<i>.mcap` (one per RLDS shard), `OUT/NAME/manifest.json` and
`OUT/NAME/stats.json`. Resumable per shard: a finished shard (renamed from its temporary name only
after `finish()`) is kept and only missing shards are converted again. Episodes with fewer than two
steps or no instruction are dropped and counted (octo/openvla drop them too).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Iterable

from dynin_jax.data.mcap_shards import DEFAULT_CHUNK, ShardError, ShardReader, ShardWriter
from dynin_jax.data.rlds import RLDSDataset
from dynin_jax.data.stats import compute_shard_dir_stats, write_stats
from dynin_jax.data.tfrecord import SkipReport
from dynin_jax.data.transforms import REGISTRY_PATH, load_registry, standardize

MANIFEST = "manifest.json"


def _shard_done(path: str) -> dict | None:
    if not os.path.exists(path):
        return None
    try:
        with ShardReader(path) as sh:
            return {"file": os.path.basename(path), "episodes": len(sh.episodes),
                    "episode_steps": [e.num_steps for e in sh.episodes],
                    "steps": sum(e.num_steps for e in sh.episodes),
                    "transitions": sum(e.num_steps - 1 for e in sh.episodes)}
    except ShardError:
        return None


def _write_json(path: str, doc: dict) -> None:
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump(doc, f, indent=1)
    os.replace(tmp, path)


def convert_source(rlds_dir: str, source: str, out_root: str, *, split: str = "train",
                   registry: str = REGISTRY_PATH, skip_corrupt: bool = False, chunk_size: int = DEFAULT_CHUNK,
                   progress: bool = True) -> dict:
    """Converts every shard of `split`; returns the manifest (also written to OUT/NAME/manifest.json)."""
    specs = load_registry(registry)
    if source not in specs:
        raise ValueError(f"--source {source!r} is not in the registry {registry}")
    spec = specs[source]
    if not spec.trainable:
        raise ValueError(f"source {source!r} has action_space={spec.action_space!r}: no 7-D mapping")
    ds = RLDSDataset.open(rlds_dir)
    paths = ds.shard_paths(split)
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
            done = _shard_done(target)
            if done is not None:  # resume: finished shards are kept
                shards.append({**done, "rlds_shard": os.path.basename(rlds_path), "resumed": True})
                if bar is not None:
                    bar.update(ds.splits[split].shard_lengths[i] if ds.splits[split].shard_lengths else 0)
                continue
            with ShardWriter(target, source=source, hz=spec.hz, roles=roles, channel_order=spec.channel_order,
                             chunk_size=chunk_size, extra={"rlds_shard": os.path.basename(rlds_path),
                                                           "split": split}) as w:
                for raw in ds.iter_shard(rlds_path, shard_index=i, skip=skip, keys=keys):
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
            done = _shard_done(target)
            shards.append({**done, "rlds_shard": os.path.basename(rlds_path)})
            _write_json(os.path.join(out_dir, MANIFEST), _manifest(source, rlds_dir, split, spec, shards, counts,
                                                                   skip, complete=False))
    finally:
        if bar is not None:
            bar.close()
    manifest = _manifest(source, rlds_dir, split, spec, shards, counts, skip, complete=True)
    if sum(s["episodes"] for s in shards):
        write_stats(out_dir, compute_shard_dir_stats(out_dir, source))
    _write_json(os.path.join(out_dir, MANIFEST), manifest)
    return manifest


def _manifest(source, rlds_dir, split, spec, shards, counts, skip, complete):
    return {"source": source, "format": "dynin-mcap-v1", "complete": complete,
            "rlds": os.path.abspath(rlds_dir), "split": split, "hz": spec.hz,
            "cameras": {r: k for r, k in spec.cameras.items() if k}, "filters": list(spec.filters),
            "num_episodes": sum(s["episodes"] for s in shards), "num_steps": sum(s["steps"] for s in shards),
            "num_transitions": sum(s["transitions"] for s in shards), "shards": shards,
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
    m = convert_source(a.rlds, a.source, a.out, split=a.split, registry=a.registry, skip_corrupt=a.skip_corrupt,
                       chunk_size=a.chunk_size, progress=not a.no_progress)
    print(json.dumps({k: m[k] for k in ("source", "num_episodes", "num_transitions", "conversion")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
