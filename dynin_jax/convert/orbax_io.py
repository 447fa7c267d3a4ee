"""Our side of the conversion: read a trainer checkpoint's params one leaf at a time, write an
imported checkpoint (items `params` + `meta`) that `Trainer.load_weights` / `run.init_weights_from`
restores.

The checkpoint format is the trainer's (`dynin_jax.train.checkpoint`): `<dir>/<step>/{params,
opt_state, meta}`. Only `params` and `meta` are read; `opt_state` is never touched.

`ParamReader.chunks(path)` yields a leaf in pieces aligned to its storage chunks, read through
TensorStore from Orbax's on-disk arrays (zarr inside OCDBT): host memory holds one chunk (plus
TensorStore's decode buffer), not the leaf. Orbax caps a chunk at 2 GiB on local disks (and a
sharded save writes one chunk per shard), so an 8B export never holds more than ~2 x 2 GiB of
source data. If the arrays cannot be opened that way (another Orbax layout), the whole leaf is
restored through Orbax's partial restore instead: same values, one leaf of memory.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import os
from typing import Any, Iterator

import jax
import numpy as np
import orbax.checkpoint as ocp
import tensorstore as ts

from dynin_jax import model as model_lib
from dynin_jax.convert.errors import ConversionError
from dynin_jax.model.config import ModelConfig
from dynin_jax.tokens import TokenSpace
from dynin_jax.train.checkpoint import Checkpointer, check_step_complete, resolve_weights_path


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
        return Checkpointer(directory, keep=10**6).read_meta(step)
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
        try:
            check_step_complete(directory, step, ("params", "meta"))
        except Exception as e:
            raise ConversionError("cannot read checkpoint", str(e)) from e
        self.params_dir = os.path.join(self.where, "params")
        self._ckptr = ocp.PyTreeCheckpointer()
        try:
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
        name = ".".join(keys)
        base = os.path.abspath(self.params_dir)
        kvstores = ({"driver": "ocdbt", "base": f"file://{base}", "path": name},
                    {"driver": "file", "path": os.path.join(base, name)})
        for kv in kvstores:
            for driver in ("zarr", "zarr3"):
                try:
                    t = ts.open({"driver": driver, "kvstore": kv}, open=True, read=True).result()
                except Exception:  # not this layout; try the next
                    continue
                if tuple(t.shape) == shape and np.dtype(t.dtype.numpy_dtype) == dtype:
                    return t
        return None

    def chunks(self, path: str) -> Iterator[tuple[tuple[slice, ...], np.ndarray]]:
        """(region, values) pieces covering leaf `path` once, aligned to its storage chunks."""
        t = self._open_direct(path) if self.direct else None
        if t is None:
            arr = self.read(path)
            yield tuple(slice(0, n) for n in arr.shape), arr
            return
        shape = tuple(t.shape)
        layout = t.chunk_layout
        chunk = (layout.read_chunk.shape or layout.write_chunk.shape) if layout is not None else None
        chunk = tuple(int(c) if c else n for c, n in zip(chunk, shape)) if chunk else shape
        grid = [range(math.ceil(n / c)) for n, c in zip(shape, chunk)]
        for cell in itertools.product(*grid):
            region = tuple(slice(i * c, min((i + 1) * c, n)) for i, c, n in zip(cell, chunk, shape))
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


def _host_device():
    """The CPU device (the params stay in host memory on a GPU machine too), else the default."""
    try:
        return jax.devices("cpu")[0]
    except RuntimeError:  # JAX_PLATFORMS excludes cpu
        return jax.devices()[0]


def write_checkpoint(out_dir: str, step: int, cfg: ModelConfig, arrays: dict[str, np.ndarray],
                     meta: dict[str, Any]) -> str:
    """Saves `arrays` (param path -> array in the model's shape and param dtype) as the params item
    and `meta` as the meta item of step `step` under `out_dir`. Orbax writes the step under a
    temporary name and renames it when complete. Returns the step directory.

    Takes ownership of `arrays`: it is emptied as each leaf moves into a jax.Array, so the params
    exist once in memory (Orbax saves jax.Arrays with one host copy less than numpy arrays).
    """
    _, abstract = model_lib.abstract_params(cfg)

    def leaf(p, x):
        name = param_path(_key_names(p))
        a = arrays.pop(name)
        if tuple(a.shape) != tuple(x.shape) or np.dtype(a.dtype) != np.dtype(x.dtype):
            raise ValueError(f"write_checkpoint: {name} is {a.dtype}{tuple(a.shape)}, the model expects "
                             f"{np.dtype(x.dtype)}{tuple(x.shape)}")
        return jax.device_put(a, _host_device())

    state = jax.tree_util.tree_map_with_path(leaf, abstract)
    out_dir = os.path.abspath(out_dir)
    mngr = ocp.CheckpointManager(out_dir, options=ocp.CheckpointManagerOptions(create=True))
    try:
        if step in mngr.all_steps():
            raise ConversionError("cannot write checkpoint", f"{out_dir}/{step} already exists")
        mngr.save(step, args=ocp.args.Composite(params=ocp.args.StandardSave(state),
                                                meta=ocp.args.JsonSave(meta)))
        mngr.wait_until_finished()
    finally:
        mngr.close()
    return os.path.join(out_dir, str(step))


def model_config_dict(cfg: ModelConfig) -> dict[str, Any]:
    return dataclasses.asdict(cfg)
