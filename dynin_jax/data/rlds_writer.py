"""Write RLDS datasets in the TFDS on-disk format, without TensorFlow (tests, generated tiny data).

The feature tree is built from nested dicts of leaves (`image_leaf`, `tensor_leaf`, `text_leaf`), so a
key with a slash inside one name (kuka's `clip_function_input/base_pose_tool_reached`) stays one node.
Episodes are dicts {flat key: values}; values are encoded exactly as TFDS does (rlds.py documents it).
"""

from __future__ import annotations

import os
import zlib
from typing import Any, Mapping, Sequence

import numpy as np

from dynin_jax.data.example_proto import Example
from dynin_jax.data.rlds import FeatureSpec, parse_features
from dynin_jax.data.tfrecord import write_records
from dynin_jax.io.files import atomic_json

_PREFIX = "tensorflow_datasets.core.features."


def image_leaf(height: int, width: int, fmt: str | None = "jpeg") -> dict:
    img = {"shape": {"dimensions": [str(height), str(width), "3"]}, "dtype": "uint8"}
    if fmt:
        img["encodingFormat"] = fmt
    return {"pythonClassName": _PREFIX + "image_feature.Image", "image": img}


def tensor_leaf(shape: Sequence[int] = (), dtype: str = "float32", encoding: str = "none") -> dict:
    t = {"shape": {"dimensions": [str(d) for d in shape]} if shape else {}, "dtype": dtype,
         "encoding": encoding}
    cls = "tensor_feature.Tensor" if shape else "scalar.Scalar"
    return {"pythonClassName": _PREFIX + cls, "tensor": t}


def text_leaf() -> dict:
    return {"pythonClassName": _PREFIX + "text_feature.Text", "text": {}}


def features_dict(children: Mapping[str, dict]) -> dict:
    return {"pythonClassName": _PREFIX + "features_dict.FeaturesDict",
            "featuresDict": {"features": {k: (features_dict(v) if "pythonClassName" not in v else v)
                                          for k, v in children.items()}}}


def episode_tree(steps: Mapping[str, Any], metadata: Mapping[str, Any] | None = None) -> dict:
    """Root of an RLDS features.json: {steps: Dataset(FeaturesDict(steps)), episode_metadata: ...}."""
    root = {"steps": {"pythonClassName": "tensorflow_datasets.core.features.dataset_feature.Dataset",
                      "sequence": {"feature": features_dict(steps), "length": "-1"}}}
    if metadata:
        root["episode_metadata"] = features_dict(metadata)
    return features_dict(root)


def _encode(ex, spec: FeatureSpec, value: Any) -> None:
    f = ex.features.feature[spec.key]
    if spec.kind == "image":
        f.bytes_list.value.extend([value] if isinstance(value, bytes) else list(value))
    elif spec.kind == "text":
        vals = [value] if isinstance(value, str) else list(value)
        f.bytes_list.value.extend(v.encode("utf-8") for v in vals)
    elif spec.encoding in ("bytes", "zlib"):
        arr = np.asarray(value, dtype=spec.dtype)
        blobs = [a.tobytes() for a in arr] if spec.in_steps else [arr.tobytes()]
        f.bytes_list.value.extend(zlib.compress(b) if spec.encoding == "zlib" else b for b in blobs)
    else:
        arr = np.asarray(value).reshape(-1)
        if spec.dtype.startswith(("float", "bfloat")):
            f.float_list.value.extend(arr.astype(np.float32).tolist())
        else:
            f.int64_list.value.extend(arr.astype(np.int64).tolist())


def serialize_episode(specs: Mapping[str, FeatureSpec], episode: Mapping[str, Any]) -> bytes:
    missing = sorted(set(specs) - set(episode))
    extra = sorted(set(episode) - set(specs))
    if missing or extra:
        raise ValueError(f"episode keys do not match the feature tree: missing {missing}, unknown {extra}")
    ex = Example()
    for key, spec in specs.items():
        _encode(ex, spec, episode[key])
    return ex.SerializeToString()


def write_rlds(directory: str, name: str, tree: dict, episodes: Sequence[Mapping[str, Any]], *,
               split: str = "train", episodes_per_shard: int = 4, version: str = "0.1.0") -> list[str]:
    """Writes features.json, dataset_info.json and `name-split.tfrecord-XXXXX-of-YYYYY` shards."""
    os.makedirs(directory, exist_ok=True)
    specs = parse_features(tree)
    chunks = [episodes[i:i + episodes_per_shard] for i in range(0, len(episodes), episodes_per_shard)] or [[]]
    paths = []
    for i, chunk in enumerate(chunks):
        p = os.path.join(directory, f"{name}-{split}.tfrecord-{i:05d}-of-{len(chunks):05d}")
        write_records(p, (serialize_episode(specs, ep) for ep in chunk))
        paths.append(p)
    info = {"name": name, "version": version, "fileFormat": "tfrecord", "moduleName": "dynin_jax.synthetic",
            "splits": [{"name": split, "numBytes": str(sum(os.path.getsize(p) for p in paths)),
                        "shardLengths": [str(len(c)) for c in chunks],
                        "filepathTemplate": "{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}"}]}
    for fname, doc in (("features.json", tree), ("dataset_info.json", info)):
        atomic_json(os.path.join(directory, fname), doc, indent=1)
    return paths
