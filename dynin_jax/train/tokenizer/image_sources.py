"""Pluggable image data for the tokenizer trainer.

An image source is any `source(step: int) -> uint8[B, H, W, 3]` (numpy or jax array), a pure
function of the step so a resumed run sees the same batches. `make_image_source` builds the
built-in ones from `data` settings; pass your own (e.g. simulator renders) to
`train.tokenizer.trainer.run(cfg, workdir, image_source=..., heldout=...)`.

  scenes  generated tabletop scenes (scenes.py), rendered on the accelerator
  reach   frames of dynin_jax.data.synthetic reach episodes (the tiny main config's images)
  frames  simulator renders: both cameras of mjx_libero demo shards (a directory of .mcap/.npz
          files as written by `recipes.collect_demos`, one file, or an .npz with `images`
          uint8[N, H, W, 3] and optional `episode` int[N], as `recipes.sim_frames` writes); every `heldout_every`-th episode is
          held out, so held-out frames come from episodes the training stream never sees
"""

from __future__ import annotations

import functools
import os
from typing import Callable

import jax
import numpy as np

from dynin_jax.data.demo_shards import read_demo_frames
from dynin_jax.data.synthetic import generate_dataset
from dynin_jax.train.tokenizer.scenes import render_scenes

ImageSource = Callable[[int], "np.ndarray | jax.Array"]
SOURCES = ("scenes", "reach", "frames")
_HELDOUT_SALT = 7919  # held-out images come from a seed stream the training batches never use


def _reach_frames(seed: int, num_episodes: int, image_size: int) -> np.ndarray:
    eps = generate_dataset(seed, num_episodes, image_size=image_size, num_steps=16)
    return np.concatenate([ep.images for ep in eps])


def _frame_files(path: str) -> list[str]:
    if os.path.isdir(path):
        files = sorted(os.path.join(root, f) for root, _, names in os.walk(path) for f in names
                       if f.endswith((".mcap", ".npz")))
        if not files:
            raise ValueError(f"data.frames_path={path!r} holds no .mcap or .npz demo files")
        return files
    if not os.path.exists(path):
        raise ValueError(f"data.frames_path={path!r} does not exist (expected a demo shard directory, "
                         f".mcap or .npz)")
    return [path]


@functools.lru_cache(maxsize=2)  # the trainer asks twice (training stream, held-out set): read the files once
def load_frames(path: str, image_size: int) -> tuple[np.ndarray, np.ndarray]:
    """(images uint8[N, S, S, 3], episode int32[N]) from demo files (both cameras) or an image .npz.
    The arrays are shared between calls: read-only."""
    images, episode, next_ep = [], [], 0
    for f in _frame_files(path):
        if f.endswith(".npz"):
            with np.load(f, allow_pickle=False) as z:
                if "images" in z:
                    imgs = np.asarray(z["images"])
                    eps = np.asarray(z["episode"]) if "episode" in z else np.arange(len(imgs))
                    images.append(imgs)
                    episode.append(eps.astype(np.int64) + next_ep)
                    next_ep = int(episode[-1].max()) + 1 if len(imgs) else next_ep
                    continue
        for agentview, wrist in read_demo_frames(f):
            both = np.concatenate([agentview, wrist])
            images.append(both)
            episode.append(np.full((len(both),), next_ep, np.int64))
            next_ep += 1
    if not images:
        raise ValueError(f"data.frames_path={path!r}: no frames found")
    out = np.concatenate(images)
    out.flags.writeable = False
    if out.dtype != np.uint8 or out.ndim != 4 or out.shape[1:] != (image_size, image_size, 3):
        raise ValueError(f"frames in {path!r} are {out.dtype}{list(out.shape[1:])}; data.image_size={image_size} "
                         f"expects uint8[{image_size}, {image_size}, 3] (collect demos with --image-size "
                         f"{image_size})")
    episode = np.concatenate(episode).astype(np.int32)
    episode.flags.writeable = False
    return out, episode


def split_frames(episode: np.ndarray, heldout_every: int) -> tuple[np.ndarray, np.ndarray]:
    """(train indices, held-out indices): episode e is held out when e % heldout_every == heldout_every - 1."""
    held = (episode % heldout_every) == (heldout_every - 1)
    if held.all() or not held.any():
        raise ValueError(f"{len(np.unique(episode))} episodes cannot be split with heldout_every={heldout_every}: "
                         f"need at least {heldout_every} episodes")
    return np.flatnonzero(~held), np.flatnonzero(held)


def make_image_source(kind: str, *, batch_size: int, image_size: int, seed: int = 0,
                      reach_episodes: int = 256, frames_path: str = "", heldout_every: int = 10) -> ImageSource:
    if kind == "scenes":
        base = jax.random.key(seed)
        return lambda step: render_scenes(jax.random.fold_in(base, step), batch_size, image_size)
    if kind == "reach":
        frames = _reach_frames(seed, reach_episodes, image_size)

        def source(step: int) -> np.ndarray:
            rng = np.random.default_rng([seed, step])
            return frames[rng.integers(0, len(frames), batch_size)]
        return source
    if kind == "frames":
        frames, episode = load_frames(frames_path, image_size)
        train_idx, _ = split_frames(episode, heldout_every)

        def source(step: int) -> np.ndarray:
            rng = np.random.default_rng([seed, step])
            return frames[train_idx[rng.integers(0, len(train_idx), batch_size)]]
        return source
    raise ValueError(f"data.source={kind!r}; expected one of {SOURCES} (or pass image_source=)")


def heldout_images(kind: str, *, num: int, image_size: int, seed: int = 0, frames_path: str = "",
                   heldout_every: int = 10) -> np.ndarray:
    """uint8[num, S, S, 3] disjoint from the training stream of the same seed."""
    if kind == "scenes":
        key = jax.random.fold_in(jax.random.key(seed + _HELDOUT_SALT), 0)
        return np.asarray(render_scenes(key, num, image_size))
    if kind == "reach":
        frames = _reach_frames(seed + _HELDOUT_SALT, max(1, -(-num // 17)), image_size)
        return frames[:num]
    if kind == "frames":
        frames, episode = load_frames(frames_path, image_size)
        _, held_idx = split_frames(episode, heldout_every)
        # spread over all held-out episodes rather than the first few
        pick = held_idx[np.linspace(0, len(held_idx) - 1, min(num, len(held_idx))).astype(np.int64)]
        return frames[pick]
    raise ValueError(f"data.source={kind!r}; expected one of {SOURCES} (or pass heldout=)")
