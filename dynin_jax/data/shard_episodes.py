"""MCAP shards -> tokenized episodes in memory: the source of the accelerator-resident feed (data.feed='device').

    episodes, stats = load_tokenized_episodes(shard_root, mixture, encode_images=..., encode_text=...,
                                              image_size=128, cameras=("primary",))

Frames are decoded and resized exactly as the Grain pipeline's `SampleBuilder` does (so a frame gets the same
tokens either way), shard by shard in a thread pool (each task opens its own reader), and encoded on the calling
thread in large batches (one tokenizer call per shard and camera, not one per sample). Only small datasets
belong here: every frame's tokens stay in host memory.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from typing import Callable, Mapping, Sequence

import numpy as np

from dynin_jax.data import images as image_codec
from dynin_jax.data.mcap_shards import ShardReader
from dynin_jax.data.samples import TokenizedEpisode
from dynin_jax.data.sources import index_sources, load_mixture, load_source_stats
from dynin_jax.data.transforms import REGISTRY_PATH, load_registry
from dynin_jax.tokenizers.action import ActionStats


def episode_frames(sh: ShardReader, episode: int, role: str, size: int) -> np.ndarray:
    """uint8[num_steps, size, size, 3]: every frame of one episode's `role` camera, RGB, resized."""
    steps = range(sh.episodes[episode].num_steps)
    return np.stack([image_codec.resize(np.ascontiguousarray(img), (size, size))
                     for img in sh.images(episode, role, steps, min_size=(size, size))])


def _read_shard(path: str, size: int, cameras: Sequence[str]) -> list[dict]:
    with ShardReader(path) as sh:
        return [{"frames": {r: episode_frames(sh, i, r, size) for r in cameras}, "actions": sh.actions(i),
                 "proprio": sh.proprio(i), "instruction": sh.episodes[i].instruction,
                 "steps": sh.episodes[i].num_steps}
                for i in range(len(sh.episodes))]


def load_tokenized_episodes(shard_root: str, mixture: "str | Mapping[str, float]", *,
                            encode_images: Callable[[np.ndarray], np.ndarray],
                            encode_text: Callable[[str], Sequence[int]], image_size: int,
                            cameras: Sequence[str] = ("primary",), max_instruction_tokens: int | None = None,
                            threads: int = 8) -> tuple[list[TokenizedEpisode], dict[str, ActionStats]]:
    """Every episode of the mixture's sources under `shard_root`, tokenized; and the per-source statistics.

    image_tokens int32[T+1, n_cameras * n] (views concatenated as in the pipeline), actions float32[T, d],
    proprio float32[T+1, p] where the shards store it.
    """
    weights = load_mixture(mixture, shard_root)
    sources = index_sources(shard_root, weights)
    reg = load_registry(REGISTRY_PATH)
    filtered = [s.name for s in sources if s.name in reg and "zero_action_after_norm" in reg[s.name].filters]
    if filtered:
        raise ValueError(f"data.feed='device' samples chunk starts uniformly and cannot apply the zero-action "
                         f"filter of sources {filtered}; use data.feed='host'")
    stats = load_source_stats(shard_root, [s.name for s in sources])
    jobs = [(src.name, p) for src in sources for p in src.shard_paths]
    text_cache: dict[str, np.ndarray] = {}
    out: list[TokenizedEpisode] = []
    with ThreadPoolExecutor(max(1, int(threads))) as pool:
        for (source, path), eps in zip(jobs, pool.map(lambda j: _read_shard(j[1], image_size, cameras), jobs)):
            if not eps:
                continue
            tokens = {r: np.asarray(encode_images(np.concatenate([e["frames"][r] for e in eps])), np.int32)
                      for r in cameras}
            start = 0
            for e in eps:
                n = e["steps"]
                image_tokens = np.concatenate([tokens[r][start:start + n] for r in cameras], axis=-1)
                start += n
                actions = np.asarray(e["actions"], np.float32)
                if actions.shape[0] == n:  # RLDS pairing: the last step's action follows the final frame
                    actions = actions[:-1]
                if actions.shape[0] != n - 1:
                    raise ValueError(f"{path}: an episode has {n} frames but {actions.shape[0]} actions; expected "
                                     f"{n - 1} or {n} (frames 0..T, actions 0..T-1 and an optional final no-op)")
                text = e["instruction"]
                if text not in text_cache:
                    ids = np.asarray(encode_text(text), np.int32)
                    text_cache[text] = ids[:max_instruction_tokens] if max_instruction_tokens is not None else ids
                if text_cache[text].size == 0:
                    raise ValueError(f"{path}: instruction {text!r} encodes to no tokens")
                proprio = e["proprio"]
                if proprio is not None and proprio.shape[0] != n:
                    raise ValueError(f"{path}: an episode has {n} frames but {proprio.shape[0]} proprio rows")
                out.append(TokenizedEpisode(image_tokens=image_tokens, instruction=text_cache[text],
                                            actions=actions, source=source, proprio=proprio))
    if not out:
        raise FileNotFoundError(f"no episodes in the shards under {os.path.abspath(shard_root)}")
    return out, stats
