"""Device mesh (data, fsdp, tensor) and the one table that maps logical axes to mesh axes.

Model code names logical axes only (`model.param_logical_axes`, `model.partitioning.constrain`);
this module is the single place where they meet mesh axes (MaxText style).
"""

from __future__ import annotations

import logging
import math
from typing import Any, Sequence

import jax
import numpy as np
from jax.sharding import AxisType, Mesh, NamedSharding, PartitionSpec as P

from dynin_jax.model.partitioning import logical_to_spec
from dynin_jax.train.config import MeshSection

MESH_AXES = ("data", "fsdp", "tensor")

# Weights: FSDP over the embedding dim, tensor parallel over heads / mlp / vocab.
PARAM_RULES: tuple[tuple[str, Any], ...] = (
    ("vocab", "tensor"), ("embed", "fsdp"), ("heads", "tensor"), ("mlp", "tensor"),
    ("layers", None), ("head_dim", None),
)
# Activations: batch over data x fsdp, features over tensor.
ACTIVATION_RULES: tuple[tuple[str, Any], ...] = (
    ("batch", ("data", "fsdp")), ("length", None), ("embed", None), ("mlp", "tensor"),
    ("heads", "tensor"), ("vocab", "tensor"),
)


def mesh_shape(cfg: MeshSection, num_devices: int) -> tuple[int, int, int]:
    """Resolve a -1 (fill) entry so the product equals the number of devices. Without -1 the
    product may be smaller than the device count: the mesh then uses the first devices."""
    sizes = [cfg.data, cfg.fsdp, cfg.tensor]
    if sum(s == -1 for s in sizes) > 1:
        raise ValueError(f"mesh: at most one of data/fsdp/tensor may be -1, got {sizes}")
    if any(s == 0 or s < -1 for s in sizes):
        raise ValueError(f"mesh sizes must be positive or -1, got data/fsdp/tensor={sizes}")
    fixed = math.prod(s for s in sizes if s != -1)
    if -1 in sizes:
        if num_devices % fixed:
            raise ValueError(f"mesh: {num_devices} devices are not divisible by the fixed axes "
                             f"product {fixed} (data/fsdp/tensor={sizes})")
        sizes[sizes.index(-1)] = num_devices // fixed
    if math.prod(sizes) > num_devices:
        raise ValueError(f"mesh data*fsdp*tensor={math.prod(sizes)} > {num_devices} devices "
                         f"(data/fsdp/tensor={sizes})")
    return tuple(sizes)


def make_mesh(cfg: MeshSection, devices: Sequence[jax.Device] | None = None) -> Mesh:
    devices = list(devices if devices is not None else jax.devices())
    shape = mesh_shape(cfg, len(devices))
    n = math.prod(shape)
    if n < len(devices):
        logging.getLogger("dynin_jax.train").warning(
            "mesh %s uses %d of %d devices (set a size to -1 to fill)", shape, n, len(devices))
    return Mesh(np.asarray(devices[:n]).reshape(shape), MESH_AXES, axis_types=(AxisType.Auto,) * 3)


def _fit_spec(spec: P, shape: tuple[int, ...], mesh: Mesh) -> P:
    """Drop mesh axes from dims they do not divide (small vocabularies, tiny presets)."""
    out = []
    for dim, axes in zip(shape, tuple(spec) + (None,) * (len(shape) - len(spec))):
        names = (axes,) if isinstance(axes, str) else tuple(axes or ())
        size = math.prod(mesh.shape[a] for a in names)
        out.append(axes if names and dim % size == 0 else None)
    return P(*out)


def param_shardings(mesh: Mesh, abstract_params, logical_axes) -> Any:
    """NamedSharding per parameter from its logical axes."""
    def one(x, axes):
        return NamedSharding(mesh, _fit_spec(logical_to_spec(axes, PARAM_RULES), x.shape, mesh))
    return jax.tree.map(one, abstract_params, logical_axes,
                        is_leaf=lambda t: isinstance(t, tuple) and all(isinstance(a, (str, type(None))) for a in t))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def opt_state_shardings(tx, abstract_opt_state, p_shardings, mesh: Mesh, *,
                        memory_kind: str | None = None):
    """Adam moments follow their parameter's sharding; counters are replicated.
    memory_kind='pinned_host' places the whole state in host memory (optimizer-state offload)."""
    import optax
    out = optax.tree_map_params(tx, lambda _, s: s, abstract_opt_state, p_shardings,
                                transform_non_params=lambda _: replicated(mesh),
                                is_leaf=lambda x: isinstance(x, NamedSharding))
    if memory_kind is not None:
        out = jax.tree.map(lambda s: s.with_memory_kind(memory_kind), out)
    return out


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Leading (batch) dim over data x fsdp, the rest replicated."""
    return NamedSharding(mesh, P(("data", "fsdp")))


def shard_batch(batch: dict[str, np.ndarray], mesh: Mesh) -> dict[str, jax.Array]:
    """Assemble a global batch from this process's slice (multi-host safe)."""
    n = mesh.shape["data"] * mesh.shape["fsdp"]
    sharding = batch_sharding(mesh)
    out = {}
    for k, v in batch.items():
        global_b = v.shape[0] * jax.process_count()
        if global_b % n:
            raise ValueError(f"batch[{k!r}] has global batch {global_b}, not divisible by "
                             f"data*fsdp={n} devices")
        out[k] = jax.make_array_from_process_local_data(sharding, v)
    return out
