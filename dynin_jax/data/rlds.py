"""RLDS / TFDS datasets read without TensorFlow (reference oxe_data.md §1).

    <dir>/                        (or <dir>/<version>/; the highest version that has features.json)
      dataset_info.json           name, version, splits (shardLengths = episodes per shard)
      features.json               TFDS feature tree -> flat keys (`parse_features`)
      <name>-<split>.tfrecord-00000-of-00064 ...

One episode is one `tf.train.Example`. Every `steps/...` leaf stacks the T steps on a new leading axis,
written flat; `decode_episode` rebuilds per-step arrays keyed by the path below `steps/` (flat keys are
never split on "/": kuka has `clip_function_input/base_pose_tool_reached`). Images stay encoded bytes
(their format is sniffed from the magic bytes); zlib/bytes-encoded tensors are inflated; float64 leaves
arrive as float32 (TFDS writes them so). Reading streams one shard and one record at a time.
"""

from __future__ import annotations

import dataclasses
import glob
import json
import math
import os
import re
import zlib
from typing import Any, Iterator, Sequence

import numpy as np
from google.protobuf.message import DecodeError

from dynin_jax.data import example_proto
from dynin_jax.data.tfrecord import SkipReport, TFRecordError, iter_records

JPEG_MAGIC = b"\xff\xd8\xff"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_INT_DTYPES = {"int8", "int16", "int32", "int64", "uint8", "uint16", "uint32"}
_FLOAT_DTYPES = {"float16", "float32", "float64", "bfloat16"}


class RLDSError(ValueError):
    """A dataset directory, feature tree or episode that does not match the RLDS format."""


def sniff_image_format(data: bytes) -> str:
    """'jpeg' or 'png' from the magic bytes (OXE sets often declare no encodingFormat)."""
    if data[:3] == JPEG_MAGIC:
        return "jpeg"
    if data[:8] == PNG_MAGIC:
        return "png"
    raise RLDSError(f"image bytes start with {data[:8].hex()}: neither JPEG (ffd8ff) nor PNG (89504e47...)")


def decode_codepoints(codes: np.ndarray) -> str:
    """Zero-padded Unicode code points (language_table `instruction`, int32[512]) -> str."""
    c = np.asarray(codes).reshape(-1)
    return "".join(chr(int(x)) for x in c[c != 0])


# ---- features.json ------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class FeatureSpec:
    """One leaf of the feature tree.

    key: flat key below the top level (`steps/observation/image`, `episode_metadata/file_path`).
    kind: "image" | "tensor" | "text" | "unsupported" (nested sequences: rare in OXE).
    shape: per-step shape for `steps/...` leaves (episode shape otherwise); -1 = unknown dim.
    encoding: tensors "none" | "bytes" | "zlib"; images the declared format ("jpeg", "png" or "").
    """

    key: str
    kind: str
    dtype: str
    shape: tuple[int, ...]
    encoding: str

    @property
    def in_steps(self) -> bool:
        return self.key.startswith("steps/")


def _dims(node: dict) -> tuple[int, ...]:
    return tuple(int(d) for d in node.get("shape", {}).get("dimensions", []))


def parse_features(tree: dict) -> dict[str, FeatureSpec]:
    """features.json (TFDS Feature proto as JSON) -> {flat key: FeatureSpec}."""
    out: dict[str, FeatureSpec] = {}

    def walk(node: dict, prefix: str, in_sequence: bool) -> None:
        if not isinstance(node, dict):
            raise RLDSError(f"features.json: node {prefix or '<root>'} is {type(node).__name__}, "
                            "expected an object")
        if "featuresDict" in node:
            for name, child in node["featuresDict"].get("features", {}).items():
                walk(child, f"{prefix}/{name}" if prefix else name, in_sequence)
        elif "sequence" in node:
            if in_sequence:  # sequence inside steps: ragged values, not needed for OXE actions
                out[prefix] = FeatureSpec(prefix, "unsupported", "", (), "sequence")
            else:
                walk(node["sequence"].get("feature", {}), prefix, True)
        elif "image" in node:
            img = node["image"]
            out[prefix] = FeatureSpec(prefix, "image", img.get("dtype", "uint8"), _dims(img),
                                      img.get("encodingFormat", ""))
        elif "tensor" in node:
            t = node["tensor"]
            dtype = t.get("dtype", "")
            kind = "text" if dtype == "string" else "tensor"
            out[prefix] = FeatureSpec(prefix, kind, dtype, _dims(t), t.get("encoding", "none") or "none")
        elif "text" in node:
            out[prefix] = FeatureSpec(prefix, "text", "string", (), "none")
        else:
            keys = sorted(k for k in node if k not in ("pythonClassName", "description", "metadata"))
            raise RLDSError(f"features.json: node {prefix or '<root>'} has no featuresDict/sequence/"
                            f"image/tensor/text content (keys {keys})")

    walk(tree, "", False)
    return out


# ---- dataset_info.json --------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class SplitInfo:
    name: str
    shard_lengths: tuple[int, ...]  # episodes per shard
    num_bytes: int
    template: str

    @property
    def num_episodes(self) -> int:
        return sum(self.shard_lengths)


def _shard_name(template: str, name: str, split: str, i: int, n: int) -> str:
    return (template.replace("{DATASET}", name).replace("{SPLIT}", split).replace("{FILEFORMAT}", "tfrecord")
            .replace("{SHARD_X_OF_Y}", f"{i:05d}-of-{n:05d}"))


@dataclasses.dataclass
class RLDSDataset:
    """A dataset directory: feature specs, splits and streamed episodes."""

    directory: str
    name: str
    version: str
    features: dict[str, FeatureSpec]
    splits: dict[str, SplitInfo]

    @classmethod
    def open(cls, directory: str) -> "RLDSDataset":
        directory = resolve_version_dir(directory)
        feat_path = os.path.join(directory, "features.json")
        info_path = os.path.join(directory, "dataset_info.json")
        for p, what in ((feat_path, "the TFDS feature tree"), (info_path, "names, splits and shard lengths")):
            if not os.path.exists(p):
                raise RLDSError(f"{p} is missing: an RLDS dataset directory needs it ({what})")
        try:
            with open(feat_path) as f:
                features = parse_features(json.load(f))
            with open(info_path) as f:
                info = json.load(f)
        except json.JSONDecodeError as e:
            raise RLDSError(f"{directory}: invalid JSON ({e})") from e
        name = info.get("name") or os.path.basename(os.path.dirname(directory))
        fmt = info.get("fileFormat", "tfrecord")
        if fmt != "tfrecord":
            raise RLDSError(f"{info_path}: fileFormat={fmt!r}; only 'tfrecord' is supported")
        splits = {}
        for s in info.get("splits", []):
            splits[s["name"]] = SplitInfo(
                s["name"], tuple(int(x) for x in s.get("shardLengths", [])), int(s.get("numBytes", 0) or 0),
                s.get("filepathTemplate", "{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}"))
        if not splits:
            raise RLDSError(f"{info_path} lists no splits")
        if "steps/is_first" not in features and not any(k.startswith("steps/") for k in features):
            raise RLDSError(f"{feat_path} has no steps/... features: not an RLDS episode dataset")
        return cls(directory, name, str(info.get("version", "")), features, splits)

    def shard_paths(self, split: str) -> list[str]:
        if split not in self.splits:
            raise RLDSError(f"{self.directory}: no split {split!r}; have {sorted(self.splits)}")
        s = self.splits[split]
        n = len(s.shard_lengths)
        if n:
            paths = [os.path.join(self.directory, _shard_name(s.template, self.name, split, i, n))
                     for i in range(n)]
        else:
            paths = sorted(glob.glob(os.path.join(self.directory, f"{self.name}-{split}.tfrecord*")))
        missing = [p for p in paths if not os.path.exists(p)]
        if missing:
            raise RLDSError(f"{len(missing)} shard file(s) of split {split!r} are missing, first "
                            f"{missing[0]}")
        return paths

    def iter_episodes(self, split: str = "train", *, shards: Sequence[int] | None = None,
                      skip: SkipReport | None = None, keys: Sequence[str] | None = None
                      ) -> Iterator["RawEpisode"]:
        """Streams the episodes of `split` (optionally only the given shard indices), shard by shard.

        skip: None raises on corrupt records / undecodable Examples; a SkipReport counts and skips them.
        keys: decode only these flat keys (default: all supported leaves).
        """
        paths = self.shard_paths(split)
        for si in (range(len(paths)) if shards is None else shards):
            yield from self.iter_shard(paths[si], shard_index=si, skip=skip, keys=keys)

    def iter_shard(self, path: str, *, shard_index: int = 0, skip: SkipReport | None = None,
                   keys: Sequence[str] | None = None) -> Iterator["RawEpisode"]:
        for i, (offset, data) in enumerate(iter_records(path, skip=skip)):
            try:
                ex = example_proto.parse_example(data)
                yield decode_episode(ex, self.features, path=path, offset=offset, index=i,
                                     shard_index=shard_index, keys=keys)
            except (DecodeError, RLDSError) as e:
                err = TFRecordError(path, i, offset, f"episode does not decode: {e}")
                if skip is None:
                    raise err from e
                skip.add(err, len(data) + 16)


def resolve_version_dir(directory: str) -> str:
    """`directory` itself when it holds features.json or dataset_info.json, else its highest version subdir."""
    if not os.path.isdir(directory):
        raise RLDSError(f"RLDS dataset directory {directory} does not exist")
    if any(os.path.exists(os.path.join(directory, f)) for f in ("features.json", "dataset_info.json")):
        return directory
    versions = [d for d in os.listdir(directory) if re.fullmatch(r"\d+\.\d+\.\d+", d)
                and os.path.isdir(os.path.join(directory, d))]
    if not versions:
        raise RLDSError(f"{directory} has no features.json and no version subdirectory (x.y.z)")
    best = max(versions, key=lambda v: tuple(int(x) for x in v.split(".")))
    return os.path.join(directory, best)


# ---- episodes -----------------------------------------------------------------------------------
@dataclasses.dataclass
class RawEpisode:
    """One decoded RLDS episode, before per-source standardization.

    steps: {key below `steps/`: array [T, *shape] | list[bytes] (images, T) | list[str] (text, T)}
    metadata: {key below `episode_metadata/`: array | bytes | str}
    """

    steps: dict[str, Any]
    metadata: dict[str, Any]
    num_steps: int
    path: str = ""
    offset: int = 0
    index: int = 0
    shard_index: int = 0

    @property
    def episode_id(self) -> str:
        return f"{os.path.basename(self.path)}:{self.index}"


def _list(ex, key: str, spec: FeatureSpec, where: str):
    feats = ex.features.feature
    if key not in feats:
        if spec.kind == "tensor" and f"{key}/value" in feats:
            raise RLDSError(f"{where}: feature {key!r} is stored as {key}/value + {key}/shape "
                            "(tensor with >= 2 unknown dims), which is not supported")
        raise RLDSError(f"{where}: feature {key!r} declared in features.json is missing")
    return example_proto.feature_value(feats[key])


def _decode_tensor(values, spec: FeatureSpec, n: int | None, where: str) -> np.ndarray:
    """values of one leaf -> array [n, *shape] (n=None: no leading step axis)."""
    shape = list(spec.shape)
    lead = [] if n is None else [n]
    dtype = spec.dtype
    if spec.encoding in ("bytes", "zlib"):
        blobs = list(values)
        if n is not None and len(blobs) != n:
            raise RLDSError(f"{where}: {spec.key} has {len(blobs)} encoded blobs for {n} steps")
        np_dtype = np.dtype("bool" if dtype == "bool" else dtype)
        arrs = [np.frombuffer(zlib.decompress(b) if spec.encoding == "zlib" else b, np_dtype)
                for b in (blobs if n is not None else blobs[:1])]
        try:
            arrs = [a.reshape(shape) if -1 not in shape else a.reshape([-1 if d < 0 else d for d in shape])
                    for a in arrs]
        except ValueError as e:
            raise RLDSError(f"{where}: {spec.key} blob does not reshape to {shape} ({e})") from e
        return np.stack(arrs) if n is not None else arrs[0]
    arr = np.asarray(values)
    known = math.prod(d for d in shape if d >= 0)
    unknown = sum(d < 0 for d in shape)
    steps = 1 if n is None else n
    if unknown > 1:
        raise RLDSError(f"{where}: {spec.key} has {unknown} unknown dims; not supported")
    if unknown == 1:
        denom = steps * known
        if denom == 0:
            shape = [0 if d < 0 else d for d in shape]
        elif arr.size % denom:
            raise RLDSError(f"{where}: {spec.key} has {arr.size} values, not a multiple of {steps} x {known}")
        else:
            shape = [arr.size // denom if d < 0 else d for d in shape]
    expected = steps * math.prod(shape)
    if arr.size != expected:
        raise RLDSError(f"{where}: {spec.key} has {arr.size} values, expected {steps} steps x "
                        f"{shape} = {expected}")
    arr = arr.reshape(lead + shape)
    if dtype == "bool":
        return arr != 0
    if dtype == "uint64":
        return arr.astype(np.int64).view(np.uint64)
    if dtype in _INT_DTYPES:
        return arr.astype(dtype)
    if dtype in _FLOAT_DTYPES:
        return arr.astype(np.float32)  # float64 leaves are stored as float32 on the wire
    raise RLDSError(f"{where}: {spec.key} has unsupported dtype {dtype!r}")


def decode_episode(ex, specs: dict[str, FeatureSpec], *, path: str = "", offset: int = 0, index: int = 0,
                   shard_index: int = 0, keys: Sequence[str] | None = None) -> RawEpisode:
    """tf.train.Example of one episode -> RawEpisode. T = len(steps/is_first) (else the first step leaf)."""
    where = f"{path}: record {index} at byte offset {offset}"
    feats = ex.features.feature
    wanted = set(keys) if keys is not None else None
    if "steps/is_first" in feats:
        n = len(example_proto.feature_value(feats["steps/is_first"]))
    else:
        first = next((s for s in specs.values() if s.in_steps and s.kind in ("image", "text")), None)
        if first is None or first.key not in feats:
            raise RLDSError(f"{where}: cannot tell the number of steps (no steps/is_first)")
        n = len(example_proto.feature_value(feats[first.key]))
    steps: dict[str, Any] = {}
    meta: dict[str, Any] = {}
    for key, spec in specs.items():
        if spec.kind == "unsupported" or (wanted is not None and key not in wanted
                                          and key != "steps/is_first"):
            continue
        values = _list(ex, key, spec, where)
        count = n if spec.in_steps else None
        if spec.kind == "image":
            val = list(values)
            if count is not None and len(val) != count:
                raise RLDSError(f"{where}: {key} has {len(val)} images for {count} steps")
            if count is None:
                val = val[0] if val else b""
        elif spec.kind == "text":
            val = [v.decode("utf-8", errors="replace") for v in values]
            if count is not None and len(val) != count:
                raise RLDSError(f"{where}: {key} has {len(val)} strings for {count} steps")
            if count is None:
                val = val[0] if val else ""
        else:
            val = _decode_tensor(values, spec, count, where)
        if spec.in_steps:
            steps[key[len("steps/"):]] = val
        else:
            meta[key.split("/", 1)[1] if key.startswith("episode_metadata/") else key] = val
    return RawEpisode(steps, meta, n, path, offset, index, shard_index)
