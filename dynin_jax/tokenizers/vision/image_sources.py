"""Pluggable image data for the tokenizer trainer.

An image source is any `source(step: int) -> uint8[B, H, W, 3]` (numpy or jax array), a pure
function of the step so a resumed run sees the same batches. `make_image_source` builds the
built-in ones from `data` settings; pass your own (e.g. simulator renders) to
`lfq_trainer.run(cfg, workdir, image_source=..., heldout=...)`.

  scenes  generated tabletop scenes (scenes.py), rendered on the accelerator
  reach   frames of dynin_jax.data.synthetic reach episodes (the tiny main config's images)
"""

from __future__ import annotations

from typing import Callable

import jax
import numpy as np

from dynin_jax.tokenizers.vision.scenes import render_scenes

ImageSource = Callable[[int], "np.ndarray | jax.Array"]
SOURCES = ("scenes", "reach")
_HELDOUT_SALT = 7919  # held-out images come from a seed stream the training batches never use


def _reach_frames(seed: int, num_episodes: int, image_size: int) -> np.ndarray:
    from dynin_jax.data.synthetic import generate_dataset
    eps = generate_dataset(seed, num_episodes, image_size=image_size, num_steps=16)
    return np.concatenate([ep.images for ep in eps])


def make_image_source(kind: str, *, batch_size: int, image_size: int, seed: int = 0,
                      reach_episodes: int = 256) -> ImageSource:
    if kind == "scenes":
        base = jax.random.key(seed)
        return lambda step: render_scenes(jax.random.fold_in(base, step), batch_size, image_size)
    if kind == "reach":
        frames = _reach_frames(seed, reach_episodes, image_size)

        def source(step: int) -> np.ndarray:
            rng = np.random.default_rng([seed, step])
            return frames[rng.integers(0, len(frames), batch_size)]
        return source
    raise ValueError(f"data.source={kind!r}; expected one of {SOURCES} (or pass image_source=)")


def heldout_images(kind: str, *, num: int, image_size: int, seed: int = 0) -> np.ndarray:
    """uint8[num, S, S, 3] disjoint from the training stream of the same seed."""
    if kind == "scenes":
        key = jax.random.fold_in(jax.random.key(seed + _HELDOUT_SALT), 0)
        return np.asarray(render_scenes(key, num, image_size))
    if kind == "reach":
        frames = _reach_frames(seed + _HELDOUT_SALT, max(1, -(-num // 17)), image_size)
        return frames[:num]
    raise ValueError(f"data.source={kind!r}; expected one of {SOURCES} (or pass heldout=)")
