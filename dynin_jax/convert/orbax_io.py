"""Our side of the conversion: read a trainer checkpoint's params one leaf at a time, write an
imported checkpoint (items `params` + `meta`) that `Trainer.load_weights` / `run.init_weights_from`
restores.

The checkpoint format is `dynin_jax.io.checkpoint`'s (what the trainers write): `<dir>/<step>/{params,
opt_state, meta}`. Only `params` and `meta` are read; `opt_state` is never touched.

`ParamReader.chunks(path)` yields a leaf in pieces aligned to its storage chunks, read through
TensorStore from Orbax's on-disk arrays (zarr inside OCDBT): host memory holds one chunk (plus
TensorStore's decode buffer), not the leaf. Orbax caps a chunk at 2 GiB on local disks (and a
sharded save writes one chunk per shard), so an 8B export never holds more than ~2 x 2 GiB of
source data. If the arrays cannot be opened that way (another Orbax layout), the whole leaf is
restored through Orbax's partial restore instead: same values, one leaf of memory.

`write_checkpoint` (the import) streams the other way: each leaf is built and written before the
next one is built, so host memory holds one leaf, not the model.

Integrity: `ParamReader` checks every file of `params` and `meta` against the step's
`checksums.json` before reading (`dynin_jax.io.checkpoint.verify_step`), so a damaged step is
refused with one error naming the step, the files and the arrays; `write_checkpoint` writes one.
"""

from __future__ import annotations

import asyncio
import ctypes
import dataclasses
import glob
import os
import shutil
from typing import Any, Callable, Iterator

import jax
import numpy as np
import orbax.checkpoint as ocp
import tensorstore as ts

from dynin_jax import model as model_lib
from dynin_jax.convert.errors import ConversionError
from dynin_jax.io import checksums
from dynin_jax.io.checkpoint import quiet_orbax, read_meta_at, resolve_weights_path, verify_step
from dynin_jax.io.checksums import chunk_regions
from dynin_jax.model.config import ModelConfig
from dynin_jax.tokens import TokenSpace

_TMP_SUFFIX = ".orbax-checkpoint-tmp"  # Orbax's name for a step directory still being written
# Storage chunk cap of imported leaves (Orbax's own is 2 GiB). The import writes one chunk at a time,
# so this bounds its write buffers (8b bf16 import peak: 4.0 GB with 256 MiB chunks, 7.6 GB with 2 GiB).
_CHUNK_BYTES = 256 * 2**20


def _key_names(path) -> tuple[str, ...]:
    out = []
    for entry in path:
        name = getattr(entry, "key", getattr(entry, "name", None))
        out.append(str(entry if name is None else name))
    return tuple(out)


def param_path(keys: tuple[str, ...]) -> str:
    """('blocks', 'q_proj', 'kernel', 'value') -> 'blocks/q_proj/kernel' (the nnx.Variable's own
    'value' level, present in some flax versions' trees, is dropped)."""
    keys = keys[:-1] if keys and keys[-1] == "value" else keys
    return "/".join(keys)


def resolve_checkpoint(path: str, step: int | None = None) -> tuple[str, int]:
    """`path`: a step directory, a checkpoints directory (latest or `step`) or a run workdir that
    holds `checkpoints/`. Returns (checkpoints directory, step)."""
    path = os.path.abspath(path)
    if not os.path.isdir(path):
        raise ConversionError("cannot read checkpoint", f"{path} does not exist or is not a directory")
    if os.path.isdir(os.path.join(path, "checkpoints")) and not any(d.isdigit() for d in os.listdir(path)):
        path = os.path.join(path, "checkpoints")
    base, last = os.path.split(path)
    if last.isdigit() and os.path.exists(os.path.join(path, "_CHECKPOINT_METADATA")):
        if step is not None and step != int(last):
            raise ConversionError("cannot read checkpoint", f"{path} is step {last} but --step {step} was asked")
        return base, int(last)
    if step is not None:
        return path, int(step)
    try:
        return resolve_weights_path(path)
    except Exception as e:
        raise ConversionError("cannot read checkpoint", str(e)) from e


def read_meta(directory: str, step: int) -> dict[str, Any]:
    try:
        return read_meta_at(os.path.join(directory, str(step)))
    except Exception as e:
        raise ConversionError(f"cannot read the meta item of {directory}/{step}", str(e)) from e


def configs_from_meta(meta: dict[str, Any], where: str) -> tuple[ModelConfig, TokenSpace]:
    missing = [k for k in ("model_config", "token_space") if k not in meta]
    if missing:
        raise ConversionError(f"checkpoint {where} meta lacks fields", f"missing {missing}; found {sorted(meta)}")
    try:
        cfg = ModelConfig(**meta["model_config"])
        space = TokenSpace.from_dict(meta["token_space"])
    except (TypeError, ValueError) as e:
        raise ConversionError(f"checkpoint {where} meta is invalid", f"{type(e).__name__}: {e}") from e
    if cfg.vocab_size != space.total:
        raise ConversionError(f"checkpoint {where} meta is inconsistent",
                              f"model_config.vocab_size={cfg.vocab_size} but token_space.total={space.total}")
    return cfg, space


def expected_shapes(cfg: ModelConfig) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """param path -> (shape, dtype) of the model built from `cfg`."""
    _, abstract = model_lib.abstract_params(cfg)
    flat = jax.tree_util.tree_flatten_with_path(abstract)[0]
    return {param_path(_key_names(p)): (tuple(x.shape), np.dtype(x.dtype)) for p, x in flat}


class ParamReader:
    """Reads the params item of `<directory>/<step>` one leaf at a time (numpy arrays).

    Construction checks the stored tree against the model of `cfg` and raises one ConversionError
    listing every missing, unexpected or mis-shaped leaf.
    """

    def __init__(self, directory: str, step: int, cfg: ModelConfig, *, direct: bool = True):
        self.direct = direct  # False: always restore whole leaves through Orbax
        self.where = os.path.join(directory, str(step))
        try:  # every file of params and meta is checked against the step's checksums before it is read
            verify_step(directory, step, ("params", "meta"))
        except Exception as e:
            raise ConversionError("cannot read checkpoint", str(e)) from e
        self.params_dir = os.path.join(self.where, "params")
        self._ckptr = ocp.PyTreeCheckpointer()
        try:
            with quiet_orbax():
                md = self._ckptr.metadata(self.params_dir)
        except Exception as e:
            raise ConversionError(f"cannot read the params metadata of {self.where}",
                                  f"{type(e).__name__}: {e}") from e
        md = getattr(md, "item_metadata", md)
        tree = getattr(md, "tree", md)
        self.stored: dict[str, tuple[tuple[str, ...], tuple[int, ...], np.dtype]] = {}
        for p, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
            keys = _key_names(p)
            self.stored[param_path(keys)] = (keys, tuple(leaf.shape), np.dtype(leaf.dtype))
        want = expected_shapes(cfg)
        problems = [f"missing {k} {s}" for k, (s, _) in want.items() if k not in self.stored]
        problems += [f"unexpected {k} {v[1]}" for k, v in self.stored.items() if k not in want]
        problems += [f"{k}: stored shape {self.stored[k][1]}, model_config expects {s}"
                     for k, (s, _) in want.items() if k in self.stored and self.stored[k][1] != s]
        if problems:
            raise ConversionError(f"checkpoint {self.where} params do not match its model_config", problems)

    def _open_direct(self, path: str):
        """The leaf as a TensorStore, or None when Orbax's layout is not the one expected here."""
        keys, shape, dtype = self.stored[path]
        return checksums.open_stored_array(self.params_dir, keys, shape, dtype)

    def chunks(self, path: str) -> Iterator[tuple[tuple[slice, ...], np.ndarray]]:
        """(region, values) pieces covering leaf `path` once, aligned to its storage chunks."""
        t = self._open_direct(path) if self.direct else None
        if t is None:
            arr = self.read(path)
            yield tuple(slice(0, n) for n in arr.shape), arr
            return
        for region in chunk_regions(t):
            try:
                values = t[region].read().result()
            except Exception as e:
                raise ConversionError(f"cannot read {path} from {self.where}", f"{type(e).__name__}: {e}") from e
            yield region, np.asarray(values)
            del values  # before the next chunk is read

    def read(self, path: str) -> np.ndarray:
        keys, shape, dtype = self.stored[path]
        item: Any = jax.ShapeDtypeStruct(shape, dtype)
        args: Any = ocp.RestoreArgs(restore_type=np.ndarray, dtype=dtype)
        for k in reversed(keys):
            item, args = {k: item}, {k: args}
        try:
            out = self._ckptr.restore(self.params_dir, args=ocp.args.PyTreeRestore(
                item=item, restore_args=args, partial_restore=True))
        except Exception as e:
            raise ConversionError(f"cannot read {path} from {self.where}", f"{type(e).__name__}: {e}") from e
        for k in keys:
            out = out[k]
        arr = np.asarray(out)
        if arr.shape != shape:
            raise ConversionError(f"cannot read {path} from {self.where}", f"got shape {arr.shape}, expected {shape}")
        return arr


@dataclasses.dataclass(frozen=True)
class _Deferred:
    """A params leaf that exists only while Orbax writes it: `build()` returns it."""

    name: str
    shape: tuple[int, ...]
    dtype: np.dtype
    build: Callable[[], np.ndarray]


class _OneLeafAtATime(ocp.type_handlers.NumpyHandler):
    """Writes `_Deferred` leaves in turn: each is built, written and dropped before the next is
    built, so host memory holds one leaf (plus TensorStore's encode buffers), never the tree.

    On disk a leaf is what NumpyHandler writes for a numpy array (typestr 'np.ndarray'); only
    the scheduling differs (NumpyHandler copies every leaf up front and writes them all at once).
    """

    def __init__(self):
        super().__init__(deepcopy_host_arrays=False)  # the built array is ours alone: no copy
        self.hashes: dict[str, dict] = {}  # the checksums.json entry of each leaf written

    async def serialize(self, values, infos, args=None):
        args = args or [ocp.SaveArgs()] * len(values)
        return [ocp.future.CommitFutureAwaitingContractedSignals(self._write_in_turn(values, infos, args),
                                                                 name="one_leaf_at_a_time")]

    async def _open_and_write(self, value: np.ndarray, tspec: dict, ts_context) -> None:
        # NumpyHandler writes the whole array in one call; TensorStore then encodes and buffers all
        # of its chunks at once (8b: +5.7 GB resident for a 3.2 GB leaf of two 1.6 GB chunks).
        # One chunk at a time bounds that by one chunk (`_CHUNK_BYTES`).
        t = await ts.open(ts.Spec(tspec), create=True, open=True, context=ts_context)
        for region in chunk_regions(t):
            await t[region].write(value[region], can_reference_source_data_indefinitely=True)
            _release_freed_heap()

    async def _write_in_turn(self, values, infos, args) -> None:
        for leaf, info, arg in zip(values, infos, args):
            array = leaf.build()
            if tuple(array.shape) != leaf.shape or np.dtype(array.dtype) != leaf.dtype:
                raise ValueError(f"write_checkpoint: {leaf.name} is {array.dtype}{tuple(array.shape)}, the model "
                                 f"expects {leaf.dtype}{leaf.shape}")
            digest, _ = await asyncio.gather(asyncio.to_thread(checksums.host_hash, array),  # while it is written
                                             self._background_serialize([array], [info], [arg]))
            self.hashes[f"params/{leaf.name}"] = {"shape": list(leaf.shape), "dtype": str(leaf.dtype), "hash": digest}
            del array  # before the next leaf is built


def _release_freed_heap() -> None:
    """Hands freed heap memory back to the OS (glibc's malloc_trim; a no-op elsewhere).

    TensorStore frees its encode buffers after each write, but glibc keeps the pages in its
    per-thread arenas: without this, resident memory grew by ~40% of the bytes written (1b bf16
    import, whole-leaf writes: peak 2.0 GB instead of 1.3 GB).
    """
    try:
        ctypes.CDLL(None).malloc_trim(0)
    except (OSError, AttributeError):
        pass


def write_checkpoint(out_dir: str, step: int, cfg: ModelConfig,
                     leaves: dict[str, Callable[[], np.ndarray]], meta: dict[str, Any]) -> str:
    """Saves the params item (param path -> function returning that leaf in the model's shape and
    param dtype) and `meta` as the meta item of step `step` under `out_dir`; returns the step dir.

    Leaves are built one at a time while they are written (`_OneLeafAtATime`), so host memory
    holds the largest leaf, not the model. They are stored as numpy arrays (no `_sharding` entry),
    so a restore names its target shardings, as `Checkpointer.restore`'s callers do (without
    them Orbax returns numpy arrays). Orbax writes the step under a temporary name and renames
    it when complete, then `checksums.json` is written (each leaf is hashed when built); on any
    error the step (and `out_dir`, if this call made it) is removed, so nothing is left that a
    restore would trust or a retry would trip over.
    """
    want = expected_shapes(cfg)
    if sorted(leaves) != sorted(want):
        raise ValueError(f"write_checkpoint: leaves {sorted(set(leaves) ^ set(want))} are missing or unexpected")

    def deferred(p, _):
        name = param_path(_key_names(p))
        return _Deferred(name, want[name][0], want[name][1], leaves[name])

    state = jax.tree_util.tree_map_with_path(deferred, model_lib.abstract_params(cfg)[1])
    out_dir = os.path.abspath(out_dir)
    if os.path.exists(os.path.join(out_dir, str(step))):
        raise ConversionError("cannot write checkpoint", f"{out_dir}/{step} already exists")
    made_dir = not os.path.exists(out_dir)
    handler = _OneLeafAtATime()
    registry = ocp.type_handlers.create_type_handler_registry((_Deferred, handler))
    mngr = ocp.CheckpointManager(
        out_dir, item_handlers={"params": ocp.PyTreeCheckpointHandler(type_handler_registry=registry),
                                "meta": ocp.JsonCheckpointHandler()},
        options=ocp.CheckpointManagerOptions(create=True, enable_async_checkpointing=False))
    try:
        save_args = jax.tree.map(lambda _: ocp.SaveArgs(chunk_byte_size=_CHUNK_BYTES), state)
        mngr.save(step, args=ocp.args.Composite(params=ocp.args.PyTreeSave(state, save_args=save_args),
                                                meta=ocp.args.JsonSave(meta)))
        mngr.wait_until_finished()
        checksums.write(os.path.join(out_dir, str(step)), step, handler.hashes)
    except BaseException:
        mngr.close()
        if made_dir:
            shutil.rmtree(out_dir, ignore_errors=True)
        else:
            for tmp in glob.glob(os.path.join(glob.escape(out_dir), f"{step}{_TMP_SUFFIX}*")):
                shutil.rmtree(tmp, ignore_errors=True)
            shutil.rmtree(os.path.join(out_dir, str(step)), ignore_errors=True)  # finalized, no checksums
        raise
    mngr.close()
    return os.path.join(out_dir, str(step))


def model_config_dict(cfg: ModelConfig) -> dict[str, Any]:
    return dataclasses.asdict(cfg)
