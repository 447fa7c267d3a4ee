"""Orbax checkpoints: params, optimizer state, step and a JSON meta item (config, token space,
action statistics, data-iterator state). Orbax writes each step under a temporary name and renames
it when complete, so a crash never leaves a step that `latest_step` trusts; a damaged step is
rejected with a message naming the directory.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any

import jax
import orbax.checkpoint as ocp

ITEMS = ("params", "opt_state", "meta")


class CheckpointError(RuntimeError):
    """A checkpoint is missing, incomplete, corrupt or incompatible."""


def _step_dir(directory: str, step: int) -> str:
    return os.path.join(directory, str(step))


def check_step_complete(directory: str, step: int, items=ITEMS) -> None:
    """Raise CheckpointError unless `directory/step` holds a finalized Orbax step with `items`."""
    path = _step_dir(directory, step)
    if not os.path.isdir(path):
        raise CheckpointError(f"checkpoint step directory {path} does not exist")
    missing = [i for i in items if not os.path.isdir(os.path.join(path, i))]
    if not os.path.exists(os.path.join(path, "_CHECKPOINT_METADATA")):
        missing.append("_CHECKPOINT_METADATA")
    if missing:
        raise CheckpointError(f"checkpoint {path} is incomplete: missing {missing}. It was not "
                              "finalized (crash or preemption during save); remove it or restore "
                              "an earlier step")


class Checkpointer:
    """Thin wrapper over `ocp.CheckpointManager` with validation and clear errors."""

    def __init__(self, directory: str, *, keep: int = 3, async_save: bool = False):
        self.directory = os.path.abspath(directory)
        os.makedirs(self.directory, exist_ok=True)
        opts = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True,
                                            enable_async_checkpointing=async_save)
        self._mngr = ocp.CheckpointManager(self.directory, options=opts)

    def latest_step(self) -> int | None:
        self._mngr.reload()
        return self._mngr.latest_step()

    def all_steps(self) -> list[int]:
        self._mngr.reload()
        return list(self._mngr.all_steps())

    def save(self, step: int, params, opt_state, meta: dict[str, Any]) -> None:
        args = ocp.args.Composite(params=ocp.args.StandardSave(params),
                                  opt_state=ocp.args.StandardSave(opt_state),
                                  meta=ocp.args.JsonSave(meta))
        self._mngr.save(step, args=args, force=True)

    def wait(self) -> None:
        self._mngr.wait_until_finished()

    def close(self) -> None:
        self._mngr.wait_until_finished()
        self._mngr.close()

    def restore(self, step: int, abstract_params, abstract_opt_state=None):
        """Returns (params, opt_state or None, meta). Abstract trees carry target shardings/dtypes."""
        items = ("params", "meta") + (("opt_state",) if abstract_opt_state is not None else ())
        check_step_complete(self.directory, step, items)
        kw = dict(params=ocp.args.StandardRestore(abstract_params), meta=ocp.args.JsonRestore())
        if abstract_opt_state is not None:
            kw["opt_state"] = ocp.args.StandardRestore(abstract_opt_state)
        try:
            r = self._mngr.restore(step, args=ocp.args.Composite(**kw))
        except Exception as e:  # orbax/tensorstore raise many types; name the checkpoint
            raise CheckpointError(f"checkpoint {_step_dir(self.directory, step)} could not be "
                                  f"restored ({type(e).__name__}: {e})") from e
        _check_finite_tree(r["params"], _step_dir(self.directory, step))
        return r["params"], (r["opt_state"] if abstract_opt_state is not None else None), r["meta"]

    def read_meta(self, step: int) -> dict[str, Any]:
        check_step_complete(self.directory, step, ("meta",))
        try:
            r = self._mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
        except Exception as e:
            raise CheckpointError(f"checkpoint {_step_dir(self.directory, step)}/meta could not be "
                                  f"read ({type(e).__name__}: {e})") from e
        return r["meta"]


def _check_finite_tree(tree, where: str) -> None:
    leaves = jax.tree_util.tree_leaves_with_path(tree)
    bad = [jax.tree_util.keystr(p) for p, x in leaves
           if hasattr(x, "dtype") and jax.numpy.issubdtype(x.dtype, jax.numpy.floating)
           and not bool(jax.numpy.isfinite(x).all())]
    if bad:
        raise CheckpointError(f"checkpoint {where} holds non-finite values in {bad[:5]}")


def resolve_weights_path(path: str) -> tuple[str, int]:
    """`path` is a checkpoint directory (latest step taken) or a step directory inside one."""
    path = os.path.abspath(path)
    base, last = os.path.split(path)
    if last.isdigit() and os.path.exists(os.path.join(path, "_CHECKPOINT_METADATA")):
        return base, int(last)
    if not os.path.isdir(path):
        raise CheckpointError(f"weights checkpoint {path} does not exist")
    steps = sorted(int(d) for d in os.listdir(path) if d.isdigit())
    if not steps:
        raise CheckpointError(f"no finalized checkpoint steps in {path}")
    return path, steps[-1]


def policy_meta(cfg, action_stats: dict, *, step: int, micro_step: int,
                sensor_specs: dict | None = None) -> dict[str, Any]:
    """The meta item of a model checkpoint (what `Policy.load` and resuming read): step, micro-step (the data
    state), the TrainConfig, its token space and model config, per-source action statistics, the tokenizers of
    the PO sensor windows ({span name: SensorSpec}), versions."""
    return {"step": int(step), "micro_step": int(micro_step), "config": cfg.to_dict(),
            "token_space": cfg.token_space().to_dict(), "model_config": dataclasses.asdict(cfg.model_config()),
            "action_stats": {k: v.to_dict() for k, v in action_stats.items()},
            "sensor_specs": {k: v.to_dict() for k, v in (sensor_specs or {}).items()},
            "versions": {"jax": jax.__version__}}


def save_weights(directory: str, cfg, params, action_stats: dict, *, step: int = 1,
                 micro_step: int | None = None) -> str:
    """Writes `params` as step `step` of a model checkpoint under `directory` (no optimizer state: a
    placeholder), e.g. random weights for tests and benchmarks. Returns `directory`."""
    import jax.numpy as jnp
    ck = Checkpointer(directory)
    try:
        ck.save(step, params, {"count": jnp.zeros((), jnp.int32)},
                policy_meta(cfg, action_stats, step=step, micro_step=step if micro_step is None else micro_step))
    finally:
        ck.close()
    return directory
