"""A small generated multi-source OXE set in the native RLDS formats of four real sources.

The generated reach episodes of `synthetic.py` are written the way each source stores them, so the
whole path (TFRecord + Example + features.json, per-source transforms, MCAP, statistics, pipeline)
runs on them exactly as on real OXE:

    fractal20220817_data   JPEG (no declared format), natural_language_instruction,
                           world_vector + rotation_delta + relative gripper (R2A)
    kuka                   as fractal, plus a zlib-compressed float32 state leaf whose name has a slash
    language_table         JPEG `rgb`, code-point instruction int32[512], 2-D action (gripper ONE)
    furniture_bench_...    PNG image + wrist, 8-D action: xyz, quaternion [x, y, z, w], 1 - gripper

An Episode of T actions becomes T + 1 RLDS steps (the last observation carries a hold action), and
`expected` gives the standardized [T + 1, 7] actions that the transforms must reproduce.
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Sequence

import numpy as np

from dynin_jax.data import images as image_codec
from dynin_jax.data.convert import convert_source
from dynin_jax.data.episodes import Episode
from dynin_jax.data.rlds_writer import episode_tree, image_leaf, tensor_leaf, text_leaf, write_rlds
from dynin_jax.data.synthetic import generate_episode
from dynin_jax.data.transforms import euler_to_quat_xyzw
from dynin_jax.io.files import atomic_json

FURNITURE = "furniture_bench_dataset_converted_externally_to_rlds"
SYNTHETIC_SOURCES = ("fractal20220817_data", "kuka", "language_table", FURNITURE)


@dataclasses.dataclass
class SyntheticEpisode:
    """What one written episode must read back as: frames uint8[T+1, H, W, 3] (before JPEG),
    actions float32[T+1, 7] (standardized), instruction."""

    frames: np.ndarray
    wrist: np.ndarray
    actions: np.ndarray
    instruction: str


def _relative_gripper(g: np.ndarray) -> np.ndarray:
    """Absolute (1 open) -> the fractal relative command (+1 close, -1 open, 0 hold) that R2A inverts."""
    cmd = np.zeros_like(g)
    prev = None
    for t, x in enumerate(g):
        if prev is None or x != prev:
            cmd[t] = -1.0 if x > 0.5 else 1.0
        prev = x
    return cmd


def _texture(img: np.ndarray, rng: np.random.Generator, noise: float) -> np.ndarray:
    if noise <= 0:
        return img
    return np.clip(img.astype(np.float32) + rng.normal(0, noise, img.shape), 0, 255).astype(np.uint8)


def _wrist_view(frames: np.ndarray) -> np.ndarray:
    """A second camera: the central half of the scene, upscaled (cheap, deterministic)."""
    h, w = frames.shape[1:3]
    crop = frames[:, h // 4:h // 4 + h // 2, w // 4:w // 4 + w // 2]
    return np.ascontiguousarray(crop.repeat(2, axis=1).repeat(2, axis=2)[:, :h, :w])


def native_episode(source: str, ep: Episode, rng: np.random.Generator, *, noise: float = 0.0
                   ) -> tuple[dict, SyntheticEpisode]:
    """(flat-key RLDS episode dict, expected standardized result) for one generated Episode."""
    frames = np.stack([_texture(f, rng, noise) for f in ep.images])
    wrist = _wrist_view(frames)
    T = ep.num_steps
    a = np.concatenate([ep.actions, np.concatenate([np.zeros(6), ep.actions[-1, 6:]])[None]]).astype(np.float32)
    if source == FURNITURE:  # give the quaternion path real rotations to convert
        a[:, 3:6] = rng.normal(0, 0.2, (T + 1, 3)).astype(np.float32)
    flags = {"steps/is_first": np.arange(T + 1) == 0, "steps/is_last": np.arange(T + 1) == T,
             "steps/is_terminal": np.arange(T + 1) == T}
    expected = a.copy()
    out = dict(flags)
    out["episode_metadata/file_path"] = f"synthetic/{source}/{rng.integers(1 << 30)}"
    if source in ("fractal20220817_data", "kuka"):
        out["steps/observation/image"] = [image_codec.encode_jpeg(f) for f in frames]
        out["steps/observation/natural_language_instruction"] = [ep.instruction] * (T + 1)
        out["steps/action/world_vector"] = a[:, :3]
        out["steps/action/rotation_delta"] = a[:, 3:6]
        out["steps/action/gripper_closedness_action"] = _relative_gripper(a[:, 6])[:, None]
        if source == "kuka":
            out["steps/observation/clip_function_input/base_pose_tool_reached"] = rng.normal(
                size=(T + 1, 7)).astype(np.float32)
            out["steps/observation/gripper_closed"] = (1 - a[:, 6:7]).astype(np.float32)
    elif source == "language_table":
        codes = np.zeros((T + 1, 512), np.int32)
        cp = [ord(c) for c in ep.instruction]
        codes[:, :len(cp)] = cp
        out["steps/observation/rgb"] = [image_codec.encode_jpeg(f) for f in frames]
        out["steps/observation/instruction"] = codes
        out["steps/action"] = a[:, :2]
        expected[:, 2:6] = 0.0
        expected[:, 6] = 1.0
    elif source == FURNITURE:
        out["steps/observation/image"] = [image_codec.encode_png(f) for f in frames]
        out["steps/observation/wrist_image"] = [image_codec.encode_png(f) for f in wrist]
        out["steps/language_instruction"] = [ep.instruction] * (T + 1)
        quat = euler_to_quat_xyzw(a[:, 3:6].astype(np.float64)).astype(np.float32)
        out["steps/action"] = np.concatenate([a[:, :3], quat, 1.0 - a[:, 6:7]], axis=1)
    else:
        raise ValueError(f"synthetic source {source!r} not in {SYNTHETIC_SOURCES}")
    return out, SyntheticEpisode(frames, wrist, expected, ep.instruction)


def native_tree(source: str, image_size: int) -> dict:
    h = w = image_size
    flags = {"is_first": tensor_leaf((), "bool"), "is_last": tensor_leaf((), "bool"),
             "is_terminal": tensor_leaf((), "bool")}
    meta = {"file_path": text_leaf()}
    if source in ("fractal20220817_data", "kuka"):
        obs = {"image": image_leaf(h, w, None), "natural_language_instruction": text_leaf()}
        if source == "kuka":
            obs["clip_function_input/base_pose_tool_reached"] = tensor_leaf((7,), "float32", "zlib")
            obs["gripper_closed"] = tensor_leaf((1,), "float32", "zlib")
        act = {"world_vector": tensor_leaf((3,)), "rotation_delta": tensor_leaf((3,)),
               "gripper_closedness_action": tensor_leaf((1,))}
        return episode_tree({"observation": obs, "action": act, **flags}, meta)
    if source == "language_table":
        return episode_tree({"observation": {"rgb": image_leaf(h, w, "jpeg"),
                                             "instruction": tensor_leaf((512,), "int32")},
                             "action": tensor_leaf((2,)), **flags}, meta)
    if source == FURNITURE:
        return episode_tree({"observation": {"image": image_leaf(h, w, "png"),
                                             "wrist_image": image_leaf(h, w, "png")},
                             "language_instruction": text_leaf(), "action": tensor_leaf((8,)), **flags}, meta)
    raise ValueError(f"synthetic source {source!r} not in {SYNTHETIC_SOURCES}")


def write_synthetic_oxe(root: str, *, sources: Sequence[str] = SYNTHETIC_SOURCES, episodes_per_source: int = 8,
                        image_size: int = 32, num_steps: int = 16, seed: int = 0, episodes_per_shard: int = 4,
                        noise: float = 0.0) -> dict[str, tuple[str, list[SyntheticEpisode]]]:
    """Writes `root/<source>/0.1.0/` for each source; returns {source: (dataset dir, expected episodes)}."""
    out = {}
    for si, source in enumerate(sources):
        rng = np.random.default_rng([seed, si])
        eps, expected = [], []
        for _ in range(episodes_per_source):
            ep = generate_episode(rng, image_size=image_size, num_steps=num_steps, source=source)
            native, exp = native_episode(source, ep, rng, noise=noise)
            eps.append(native)
            expected.append(exp)
        directory = os.path.join(root, source, "0.1.0")
        write_rlds(directory, source, native_tree(source, image_size), eps,
                   episodes_per_shard=episodes_per_shard)
        out[source] = (directory, expected)
    return out


READY = "SYNTHETIC_READY.json"


def ensure_synthetic_shards(shard_root: str, *, num_episodes: int, image_size: int, num_steps: int,
                            seed: int = 0, sources: Sequence[str] = SYNTHETIC_SOURCES, progress: bool = False) -> str:
    """Generate the synthetic multi-source RLDS set under `shard_root/_rlds` and convert every source
    into `shard_root/<source>/` (the same converter real OXE goes through), plus a `pipeline.json` that
    weights the four sources equally. Idempotent: a finished root (marker file with the same settings)
    is reused; an interrupted one resumes per shard."""
    settings = {"num_episodes": num_episodes, "image_size": image_size, "num_steps": num_steps, "seed": seed,
                "sources": list(sources)}
    marker = os.path.join(shard_root, READY)
    options = os.path.join(shard_root, "pipeline.json")
    if os.path.exists(marker):
        with open(marker) as f:
            if json.load(f) == settings:
                _write_options(options, sources)
                return shard_root
        raise ValueError(f"{shard_root} holds synthetic shards made with other settings ({marker}); "
                         "delete the directory or point data.path elsewhere")
    per_source = max(1, num_episodes // len(sources))
    rlds_root = os.path.join(shard_root, "_rlds")
    made = write_synthetic_oxe(rlds_root, sources=sources, episodes_per_source=per_source, image_size=image_size,
                               num_steps=num_steps, seed=seed, episodes_per_shard=max(1, per_source // 2))
    for source, (directory, _) in made.items():
        convert_source(directory, source, shard_root, progress=progress)
    _write_options(options, sources)
    atomic_json(marker, settings)
    return shard_root


def _write_options(path: str, sources: Sequence[str]) -> None:
    """Equal weights for the generated formats (the Stage-1 weights are for real OXE sizes)."""
    if not os.path.exists(path):
        atomic_json(path, {"mixture": {s: 1.0 for s in sources}}, indent=1)
