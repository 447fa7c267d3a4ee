"""Precomputed vision tokens of a frozen tokenizer over a fixed set of frames (data.vision_token_cache).

With a frozen tokenizer and no augmentation every training frame always gets the same tokens, so they can
be computed once, in large batches, instead of by one small encoder call per sample inside the loader.
The cache maps the content of a resized frame (uint8[S, S, 3], exactly what the pipeline hands to its
`encode_images`) to its token ids:

    token_cache.npz   keys uint64[N] (sorted; 8-byte BLAKE2b of the frame bytes and shape),
                      tokens int32[N, n] (global vision ids), meta (JSON: tokenizer, image size, count)

`CachedEncoder(path, fallback)` is a drop-in `encode_images`: hits come from the table, misses (frames
that were not cached, e.g. augmented crops) go to `fallback` and are counted.
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Callable, Sequence

import numpy as np

from dynin_jax.data import images as codec
from dynin_jax.data.mcap_shards import ShardReader
from dynin_jax.io.files import atomic_path


def frame_key(image: np.ndarray) -> int:
    img = np.ascontiguousarray(image, dtype=np.uint8)
    h = hashlib.blake2b(img.tobytes(), digest_size=8, person=b"dyninvtc")
    h.update(np.asarray(img.shape, np.int64).tobytes())
    return int.from_bytes(h.digest(), "little")


def image_keys(images: np.ndarray) -> np.ndarray:
    """uint8[K, S, S, 3] -> uint64[K]."""
    return np.fromiter((frame_key(x) for x in images), np.uint64, count=len(images))


def _episode_frames(path: str, episode: int, role: str, size: int) -> np.ndarray:
    with ShardReader(path) as sh:
        steps = range(sh.episodes[episode].num_steps)
        out = [codec.resize(np.ascontiguousarray(img), (size, size))
               for img in sh.images(episode, role, steps, min_size=(size, size))]
    return np.stack(out)


def build_token_cache(shard_paths: Sequence[str], encode: Callable[[np.ndarray], np.ndarray], *, image_size: int,
                      out_path: str, role: str = "primary", batch: int = 256, threads: int = 8,
                      meta: dict | None = None) -> dict:
    """Encode every `role` frame of the shards (deduplicated) and write `out_path` atomically."""
    jobs = []
    for p in shard_paths:
        with ShardReader(p) as sh:
            jobs += [(p, i) for i in range(len(sh.episodes))]
    keys: list[np.ndarray] = []
    tokens: list[np.ndarray] = []
    seen: set[int] = set()
    pending: list[np.ndarray] = []
    pending_keys: list[int] = []
    lock = threading.Lock()

    def flush():
        if pending:
            tokens.append(np.asarray(encode(np.stack(pending)), np.int32))
            keys.append(np.asarray(pending_keys, np.uint64))
            pending.clear()
            pending_keys.clear()

    with ThreadPoolExecutor(max(1, threads)) as pool:
        for frames in pool.map(lambda j: _episode_frames(j[0], j[1], role, image_size), jobs):
            for img, k in zip(frames, image_keys(frames)):
                with lock:
                    if int(k) in seen:
                        continue
                    seen.add(int(k))
                    pending.append(img)
                    pending_keys.append(int(k))
                if len(pending) >= batch:
                    flush()
    flush()
    if not keys:
        raise ValueError(f"no {role} frames in {len(shard_paths)} shards")
    k = np.concatenate(keys)
    t = np.concatenate(tokens)
    order = np.argsort(k)
    info = {"frames": int(len(k)), "image_size": int(image_size), "role": role, "episodes": len(jobs),
            **(meta or {})}
    with atomic_path(out_path, suffix=".npz") as tmp:  # np.savez names its file *.npz
        np.savez(tmp, keys=k[order], tokens=t[order], meta=json.dumps(info))
    return info


class CachedEncoder:
    """encode_images(uint8[K, S, S, 3]) -> int32[K, n] from the cache, `fallback` for misses."""

    def __init__(self, path: str, fallback: Callable[[np.ndarray], np.ndarray] | None = None):
        if not os.path.exists(path):
            raise FileNotFoundError(f"data.vision_token_cache={path!r}: no such file")
        with np.load(path) as z:
            self.keys, self.tokens = z["keys"], z["tokens"]
            self.meta = json.loads(str(z["meta"]))
        self.fallback = fallback
        self.hits = self.misses = 0

    def __call__(self, images) -> np.ndarray:
        images = np.asarray(images)
        k = image_keys(images)
        pos = np.clip(np.searchsorted(self.keys, k), 0, len(self.keys) - 1)
        hit = self.keys[pos] == k
        out = np.empty((len(images), self.tokens.shape[1]), np.int32)
        out[hit] = self.tokens[pos[hit]]
        if not hit.all():
            if self.fallback is None:
                raise KeyError(f"{int((~hit).sum())} frames are not in the vision token cache and no fallback "
                               "encoder was given")
            out[~hit] = np.asarray(self.fallback(images[~hit]), np.int32)
        self.hits += int(hit.sum())
        self.misses += int((~hit).sum())
        return out
