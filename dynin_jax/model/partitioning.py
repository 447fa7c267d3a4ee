"""Logical-axis sharding hooks. Model code names logical axes only; the trainer maps them to a mesh.

    rules = (("batch", ("data", "fsdp")), ("embed", "fsdp"), ("mlp", "tensor"), ("vocab", "tensor"))
    with activation_sharding(mesh, rules):          # active while the forward is traced
        logits = jax.jit(apply, static_argnums=0)(graphdef, params, tokens)

Outside such a context `constrain` is the identity, so the model runs unchanged on one device.
The mesh should use `AxisType.Auto` axes: on Explicit axes `with_sharding_constraint` is an assertion.

The constraints are placed when a function is traced. `activation_sharding` also enters
`jax.set_mesh(mesh)`, which is part of jit's cache key, so a function traced outside the context is
traced again inside it; the rules themselves are not part of that key: do not jit the same function
under two different rule sets on the same mesh.
"""

from __future__ import annotations

import contextlib
import contextvars
from typing import Iterator, Sequence

import jax
from jax.sharding import Mesh, NamedSharding, PartitionSpec

MeshAxes = str | tuple[str, ...] | None
Rules = Sequence[tuple[str, MeshAxes]]

_ACTIVE: contextvars.ContextVar[tuple[Mesh, tuple] | None] = contextvars.ContextVar(
    "dynin_jax_activation_sharding", default=None)


def _as_axes(mesh_axes: MeshAxes) -> tuple[str, ...]:
    if mesh_axes is None:
        return ()
    if isinstance(mesh_axes, str):
        return (mesh_axes,)
    return tuple(mesh_axes)


def logical_to_spec(logical_axes: Sequence[str | None], rules: Rules) -> PartitionSpec:
    """Maps logical axis names to a PartitionSpec through `rules`.

    A logical name may appear in several rules; the first whose mesh axes are not yet used by an
    earlier dimension wins (a mesh axis can shard only one dimension). Unknown names, None, and
    names whose every candidate is taken stay replicated.
    """
    used: set[str] = set()
    out: list[str | tuple[str, ...] | None] = []
    for name in logical_axes:
        chosen: tuple[str, ...] = ()
        if name is not None:
            for rule_name, mesh_axes in rules:
                axes = _as_axes(mesh_axes)
                if rule_name == name and axes and not used.intersection(axes):
                    chosen = axes
                    break
        used.update(chosen)
        out.append(None if not chosen else chosen[0] if len(chosen) == 1 else chosen)
    return PartitionSpec(*out)


@contextlib.contextmanager
def activation_sharding(mesh: Mesh, rules: Rules) -> Iterator[None]:
    """Makes `constrain` apply sharding constraints on `mesh` while tracing inside this block."""
    for i, rule in enumerate(rules):
        if len(rule) != 2 or not isinstance(rule[0], str):
            raise ValueError(f"rules[{i}]={rule!r} must be a (logical_name, mesh_axes) pair")
        unknown = [a for a in _as_axes(rule[1]) if a not in mesh.axis_names]
        if unknown:
            raise ValueError(f"rules[{i}]={rule!r} names mesh axes {unknown} not in mesh.axis_names="
                             f"{tuple(mesh.axis_names)}")
    token = _ACTIVE.set((mesh, tuple(tuple(r) for r in rules)))
    try:
        with jax.set_mesh(mesh):
            yield
    finally:
        _ACTIVE.reset(token)


def constrain(x: jax.Array, logical_axes: tuple[str | None, ...]) -> jax.Array:
    """`with_sharding_constraint` by logical axes when `activation_sharding` is active, else identity."""
    active = _ACTIVE.get()
    if active is None:
        return x
    if len(logical_axes) != x.ndim:
        raise ValueError(f"constrain: logical_axes={logical_axes} has {len(logical_axes)} names for an "
                         f"array of shape {x.shape}")
    mesh, rules = active
    return jax.lax.with_sharding_constraint(x, NamedSharding(mesh, logical_to_spec(logical_axes, rules)))
