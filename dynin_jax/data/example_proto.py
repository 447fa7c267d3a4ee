"""`tf.train.Example` message classes built at import from descriptors, without TensorFlow.

Wire-compatible with `tensorflow/core/example/{example,feature}.proto` (field numbers below). The
messages live in a private descriptor pool, so they never clash with TensorFlow's own classes when
both are imported.

    Example   { Features features = 1; }
    Features  { map<string, Feature> feature = 1; }
    Feature   { oneof kind { BytesList bytes_list = 1; FloatList float_list = 2; Int64List int64_list = 3; } }
    BytesList { repeated bytes value = 1; }   FloatList { repeated float value = 1 [packed]; }
    Int64List { repeated int64 value = 1 [packed]; }
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

_PACKAGE = "tensorflow"
_F = descriptor_pb2.FieldDescriptorProto


def _file_descriptor() -> descriptor_pb2.FileDescriptorProto:
    fd = descriptor_pb2.FileDescriptorProto(name="dynin_jax/tf_example.proto", package=_PACKAGE,
                                            syntax="proto3")

    def message(name, fields, nested=()):
        m = fd.message_type.add(name=name)
        for fname, number, ftype, label, type_name, oneof in fields:
            f = m.field.add(name=fname, number=number, type=ftype, label=label)
            if type_name:
                f.type_name = type_name
            if oneof is not None:
                f.oneof_index = oneof
        for n in nested:
            m.nested_type.add().CopyFrom(n)
        return m

    rep, opt = _F.LABEL_REPEATED, _F.LABEL_OPTIONAL
    message("BytesList", [("value", 1, _F.TYPE_BYTES, rep, None, None)])
    message("FloatList", [("value", 1, _F.TYPE_FLOAT, rep, None, None)])
    message("Int64List", [("value", 1, _F.TYPE_INT64, rep, None, None)])
    feat = message("Feature", [("bytes_list", 1, _F.TYPE_MESSAGE, opt, f".{_PACKAGE}.BytesList", 0),
                               ("float_list", 2, _F.TYPE_MESSAGE, opt, f".{_PACKAGE}.FloatList", 0),
                               ("int64_list", 3, _F.TYPE_MESSAGE, opt, f".{_PACKAGE}.Int64List", 0)])
    feat.oneof_decl.add(name="kind")
    entry = descriptor_pb2.DescriptorProto(name="FeatureEntry")
    entry.field.add(name="key", number=1, type=_F.TYPE_STRING, label=opt)
    entry.field.add(name="value", number=2, type=_F.TYPE_MESSAGE, label=opt,
                    type_name=f".{_PACKAGE}.Feature")
    entry.options.map_entry = True
    message("Features", [("feature", 1, _F.TYPE_MESSAGE, rep, f".{_PACKAGE}.Features.FeatureEntry", None)],
            nested=[entry])
    message("Example", [("features", 1, _F.TYPE_MESSAGE, opt, f".{_PACKAGE}.Features", None)])
    return fd


_POOL = descriptor_pool.DescriptorPool()
_POOL.Add(_file_descriptor())


def _cls(name: str):
    return message_factory.GetMessageClass(_POOL.FindMessageTypeByName(f"{_PACKAGE}.{name}"))


Example = _cls("Example")
Features = _cls("Features")
Feature = _cls("Feature")


def parse_example(data: bytes):
    """Serialized bytes -> Example message (raises google.protobuf.message.DecodeError)."""
    ex = Example()
    ex.ParseFromString(data)
    return ex


def feature_value(feature) -> list | np.ndarray:
    """Feature -> list[bytes] (bytes_list), float32[n] or int64[n]; an unset feature gives []."""
    kind = feature.WhichOneof("kind")
    if kind == "bytes_list":
        return list(feature.bytes_list.value)
    if kind == "float_list":
        return np.asarray(feature.float_list.value, np.float32)
    if kind == "int64_list":
        return np.asarray(feature.int64_list.value, np.int64)
    return []


def make_example(features: Mapping[str, "Sequence[bytes] | np.ndarray | Sequence[float]"]) -> bytes:
    """Serialize {key: values} as an Example: bytes/str lists -> bytes_list, floats -> float_list,
    ints/bools -> int64_list (numpy arrays are flattened in C order)."""
    ex = Example()
    for key, values in features.items():
        f = ex.features.feature[key]
        if isinstance(values, np.ndarray) and values.dtype != object:
            if np.issubdtype(values.dtype, np.floating):
                f.float_list.value.extend(values.astype(np.float32).reshape(-1).tolist())
            elif np.issubdtype(values.dtype, np.integer) or values.dtype == np.bool_:
                f.int64_list.value.extend(values.astype(np.int64).reshape(-1).tolist())
            else:
                raise ValueError(f"make_example: feature {key!r} has unsupported dtype {values.dtype}")
            continue
        values = list(values)
        if values and all(isinstance(v, (bytes, str)) for v in values):
            f.bytes_list.value.extend(v.encode() if isinstance(v, str) else v for v in values)
        elif not values:
            f.float_list.SetInParent()
        else:
            arr = np.asarray(values)
            if np.issubdtype(arr.dtype, np.floating):
                f.float_list.value.extend(arr.astype(np.float32).tolist())
            else:
                f.int64_list.value.extend(arr.astype(np.int64).tolist())
    return ex.SerializeToString()
