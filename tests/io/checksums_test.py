"""The array hash of checksums.json against a plain-Python reference of its definition: host (numpy,
whole or chunk by chunk) and device (sharded over 8 fake devices) agree, and any one changed word
changes it."""

import itertools

import jax
import jax.numpy as jnp
import ml_dtypes
import numpy as np
import pytest

from dynin_jax.io import checksums

M = 0xFFFFFFFF


def reference_hash(x: np.ndarray) -> str:
    """sum over words w at flat index i of fmix32(w ^ (i * 0x9E3779B9 + 0x243F6A88)) mod 2**32."""
    def fmix(h):
        h ^= h >> 16
        h = (h * 0x85EBCA6B) & M
        h ^= h >> 13
        h = (h * 0xC2B2AE35) & M
        return h ^ (h >> 16)

    raw = np.ascontiguousarray(x).tobytes()
    size = x.dtype.itemsize
    words = [int.from_bytes(raw[k:k + min(size, 4)], "little") for k in range(0, len(raw), min(size, 4))]
    return f"{sum(fmix(w ^ ((i * 0x9E3779B9 + 0x243F6A88) & M)) for i, w in enumerate(words)) & M:08x}"


DTYPES = [np.float32, ml_dtypes.bfloat16, np.float16, np.int32, np.uint8, np.bool_]


@pytest.mark.parametrize("dtype", DTYPES, ids=lambda d: np.dtype(d).name)
def test_host_and_sharded_device_hashes_match_the_reference(dtype):
    x = (np.random.default_rng(0).normal(size=(8, 6, 5)) * 50).astype(dtype)
    want = reference_hash(x)
    assert checksums.host_hash(x) == want
    mesh = jax.sharding.Mesh(np.array(jax.devices()).reshape(4, 2), ("a", "b"))
    sharded = jax.device_put(jnp.asarray(x), jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("a", "b")))
    assert checksums.finish(jax.device_get(checksums._device_sum(sharded))) == want
    assert checksums.tree_hashes({"w": sharded}, "p")["p/w"] == {"shape": [8, 6, 5], "dtype": np.dtype(dtype).name,
                                                                 "hash": want}


def test_int64_words_and_scalars_match_the_reference():
    x = np.array([[1, -2, 3 << 40]], np.int64)
    assert checksums.host_hash(x) == reference_hash(x)
    assert checksums.host_hash(np.float32(2.5)) == reference_hash(np.asarray(np.float32(2.5)))
    assert checksums.host_hash(np.zeros((0, 3), np.float32)) == "00000000"


@pytest.mark.parametrize("chunk", [(1, 1, 1), (2, 4, 3), (3, 9, 11), (7, 2, 11), (7, 9, 11)])
def test_chunk_by_chunk_sums_to_the_whole(chunk, monkeypatch):
    x = np.random.default_rng(1).normal(size=(7, 9, 11)).astype(np.float32)
    total = 0
    for cell in itertools.product(*[range(0, n, c) for n, c in zip(x.shape, chunk)]):
        region = tuple(slice(a, min(a + c, n)) for a, c, n in zip(cell, chunk, x.shape))
        total += checksums.region_sum(x[region], cell, x.shape)
    assert checksums.finish(total) == reference_hash(x)
    monkeypatch.setattr(checksums, "_BLOCK_WORDS", 5)  # blocks that do not divide the rows
    assert checksums.host_hash(x) == reference_hash(x)


def test_any_single_changed_word_changes_the_hash():
    x = np.random.default_rng(2).normal(size=(4, 16)).astype(np.float32)
    base = checksums.host_hash(x)
    for i in range(x.size):
        for bit in (0, 17, 31):
            y = x.copy()
            y.reshape(-1).view(np.uint32)[i] ^= np.uint32(1 << bit)
            assert checksums.host_hash(y) != base, (i, bit)
    swapped = x.copy()
    swapped[0, [0, 1]] = swapped[0, [1, 0]]  # same values, other places
    assert checksums.host_hash(swapped) != base


def test_tree_hashes_on_the_device_path_with_host_offloaded_leaves(monkeypatch):
    """As on an accelerator (forced here on CPU): sharded and pinned_host leaves hashed where they live."""
    rng = np.random.default_rng(3)
    mesh = jax.sharding.Mesh(np.array(jax.devices()).reshape(2, 4), ("a", "b"))
    spec = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(None, "b"))
    values = {"w": rng.normal(size=(6, 8)).astype(np.float32), "mu": rng.normal(size=(4, 8)).astype(np.float32),
              "count": np.int32(7)}
    tree = {"w": jax.device_put(values["w"], spec),
            "opt": [{"mu": jax.device_put(values["mu"], spec.with_memory_kind("pinned_host"))}, values["count"]]}
    assert tree["opt"][0]["mu"].sharding.memory_kind == "pinned_host"
    monkeypatch.setattr(checksums, "_on_host", lambda x: not isinstance(x, jax.Array))
    got = checksums.tree_hashes(tree, "t")
    assert {k: v["hash"] for k, v in got.items()} == {"t/w": reference_hash(values["w"]),
                                                      "t/opt/0/mu": reference_hash(values["mu"]),
                                                      "t/opt/1": reference_hash(np.asarray(values["count"]))}
