"""Orbax checkpoints: params, optimizer state, step and a JSON meta item (config, token space,
action statistics, data-iterator state). Orbax writes each step under a temporary name and renames
it when complete, so a crash never leaves a step that `latest_step` trusts.

Integrity: once Orbax has finalized a step, `checksums.json` records a crc32c of every file and a
hash of every array (`dynin_jax.io.checksums`). Every restore (resume, weights-only load,
`Policy.load`, the converters) checks the files it reads before Orbax opens them and the restored
arrays after, and raises one `CheckpointError` naming the step, the files and the arrays. A step
without `checksums.json` (written before checksums existed) is restored with a warning, unverified.
`restore_latest(mode="latest_valid")` falls back to the newest complete, verified step.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
from typing import Any

import jax
import orbax.checkpoint as ocp

from dynin_jax.io import checksums

ITEMS = ("params", "opt_state", "meta")
RESUME_MODES = ("latest", "latest_valid")
REJECTED = "rejected"  # steps set aside by a `latest_valid` resume: <directory>/rejected/<step>
log = logging.getLogger("dynin_jax.checkpoint")
_warned_unverified: set[str] = set()


class CheckpointError(RuntimeError):
    """A checkpoint is missing, incomplete, corrupt or incompatible."""


class CorruptCheckpointError(CheckpointError):
    """A step is incomplete or its stored bytes differ from those saved (a resume may fall back)."""


def _step_dir(directory: str, step: int) -> str:
    return os.path.join(directory, str(step))


def check_step_complete(directory: str, step: int, items=ITEMS) -> None:
    """Raise CorruptCheckpointError unless `directory/step` holds a finalized Orbax step with `items`."""
    path = _step_dir(directory, step)
    if not os.path.isdir(path):
        raise CheckpointError(f"checkpoint step directory {path} does not exist")
    missing = [i for i in items if not os.path.isdir(os.path.join(path, i))]
    if not os.path.exists(os.path.join(path, "_CHECKPOINT_METADATA")):
        missing.append("_CHECKPOINT_METADATA")
    if missing:
        raise CorruptCheckpointError(f"checkpoint {path} is incomplete: missing {missing}. It was not "
                                     "finalized (crash or preemption during save); remove it or restore "
                                     "an earlier step")


@contextlib.contextmanager
def quiet_orbax():
    """Orbax logs (and re-logs) every failed read with tracebacks; the CheckpointError raised from it
    says what matters in one message."""
    loggers = [logging.getLogger(n) for n in ("absl", "orbax", "orbax.checkpoint", "tensorstore")]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        for lg, level in zip(loggers, levels):
            lg.setLevel(level)


def verify_step(directory: str, step: int, items=ITEMS) -> dict | None:
    """Checks that step `step` holds `items` and that their files (and the step's top-level files) are
    byte for byte those saved. Returns its checksums (None for a step saved without them: a warning,
    once per step). Raises one CorruptCheckpointError naming the step, the files and the arrays."""
    check_step_complete(directory, step, items)
    where = _step_dir(directory, step)
    try:
        doc = checksums.read(where)
    except ValueError as e:
        raise CorruptCheckpointError(f"checkpoint {where} (step {step}): {e}") from e
    if doc is None:
        if where not in _warned_unverified:
            _warned_unverified.add(where)
            log.warning("checkpoint %s has no %s (saved before checksums were stored, or the save was cut just "
                        "after Orbax finalized it): restored without verification", where, checksums.FILENAME)
        return None
    lost, changed = checksums.check_files(where, doc, items)
    if lost or changed:
        arrays = []  # name the arrays that read back other values, or cannot be read
        with quiet_orbax():
            for item in sorted({r.split(os.sep)[0] for r in (*lost, *changed)} & {"params", "opt_state"}):
                arrays += checksums.damaged_arrays(where, item, doc["arrays"])
        raise CorruptCheckpointError(_corrupt_message(where, step, [*lost.values(), *changed.values(), *arrays]))
    return doc


def _corrupt_message(where: str, step: int, problems: list[str]) -> str:
    body = "\n".join(f"  - {p}" for p in problems)
    return f"checkpoint {where} (step {step}) is damaged; it differs from what was saved:\n{body}"


class Checkpointer:
    """Thin wrapper over `ocp.CheckpointManager` with checksums, validation and clear errors."""

    def __init__(self, directory: str, *, keep: int = 3, async_save: bool = False):
        self.directory = os.path.abspath(directory)
        os.makedirs(self.directory, exist_ok=True)
        opts = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True,
                                            enable_async_checkpointing=async_save)
        self._mngr = ocp.CheckpointManager(self.directory, options=opts)
        self._async = async_save
        self._pending: list[tuple[int, dict]] = []  # saved steps whose checksums are not written yet

    def latest_step(self) -> int | None:
        self._mngr.reload()
        return self._mngr.latest_step()

    def all_steps(self) -> list[int]:
        self._mngr.reload()
        return list(self._mngr.all_steps())

    def save(self, step: int, params, opt_state, meta: dict[str, Any]) -> None:
        self._write_pending()
        arrays = {**checksums.tree_hashes(params, "params"), **checksums.tree_hashes(opt_state, "opt_state")}
        args = ocp.args.Composite(params=ocp.args.StandardSave(params),
                                  opt_state=ocp.args.StandardSave(opt_state),
                                  meta=ocp.args.JsonSave(meta))
        self._mngr.save(step, args=args, force=True)
        self._pending.append((int(step), arrays))
        if not self._async:
            self._write_pending()

    def _write_pending(self) -> None:
        """checksums.json of the steps saved so far, once Orbax has finalized them."""
        if not self._pending:
            return
        self._mngr.wait_until_finished()
        for step, arrays in self._pending:
            where = _step_dir(self.directory, step)
            if jax.process_index() == 0 and os.path.isdir(where):
                checksums.write(where, step, arrays)
        self._pending = []

    def wait(self) -> None:
        self._mngr.wait_until_finished()
        self._write_pending()

    def close(self) -> None:
        self.wait()
        self._mngr.close()

    def restore(self, step: int, abstract_params, abstract_opt_state=None):
        """Returns (params, opt_state or None, meta), verified. Abstract trees carry target shardings/dtypes."""
        items = ("params", "meta") + (("opt_state",) if abstract_opt_state is not None else ())
        where = _step_dir(self.directory, step)
        doc = verify_step(self.directory, step, items)
        kw = dict(params=ocp.args.StandardRestore(abstract_params), meta=ocp.args.JsonRestore())
        if abstract_opt_state is not None:
            kw["opt_state"] = ocp.args.StandardRestore(abstract_opt_state)
        try:
            with quiet_orbax():
                r = self._mngr.restore(step, args=ocp.args.Composite(**kw))
        except Exception as e:  # orbax/tensorstore raise many types; name the checkpoint
            raise CheckpointError(f"checkpoint {where} could not be restored ({checksums.short_error(e)})") from e
        opt_state = r["opt_state"] if abstract_opt_state is not None else None
        if doc is not None:
            restored = checksums.tree_hashes(r["params"], "params")
            if opt_state is not None:
                restored.update(checksums.tree_hashes(opt_state, "opt_state"))
            bad = checksums.compare_arrays(doc["arrays"], restored)
            if bad:
                raise CorruptCheckpointError(_corrupt_message(where, step, bad))
        _check_finite_tree(r["params"], where)
        return r["params"], opt_state, r["meta"]

    def restore_latest(self, abstract_params, abstract_opt_state=None, *, mode: str = "latest"):
        """(step, (params, opt_state, meta)) of the newest step, or None when there is none.

        mode "latest": that step or its CheckpointError. "latest_valid": the newest complete, verified
        step; newer damaged or incomplete steps are moved to `<directory>/rejected/` (so the resumed
        run can save those steps again) and a warning names each and why."""
        if mode not in RESUME_MODES:
            raise ValueError(f"resume_from={mode!r} must be one of {list(RESUME_MODES)}")
        steps = sorted(self.all_steps(), reverse=True)
        if not steps:
            return None
        if mode == "latest":
            try:
                return steps[0], self.restore(steps[0], abstract_params, abstract_opt_state)
            except CorruptCheckpointError as e:
                if len(steps) > 1:
                    raise CorruptCheckpointError(f"{e}\nTo resume from the newest complete, verified earlier "
                                                 f"step instead, set run.resume_from=latest_valid (train.py "
                                                 f"--config.run.resume_from=latest_valid; earlier steps: "
                                                 f"{steps[1:]})") from e
                raise
        skipped = []
        for step in steps:
            try:
                out = self.restore(step, abstract_params, abstract_opt_state)
            except CorruptCheckpointError as e:
                skipped.append((step, e))
                continue
            for bad, _ in skipped:
                self._set_aside(bad)
            if skipped:
                log.warning("resuming from step %d of %s, the newest complete, verified step; set aside in %s: %s",
                            step, self.directory, os.path.join(self.directory, REJECTED),
                            "; ".join(f"step {s}: {str(e).splitlines()[0]}" for s, e in skipped))
            return step, out
        raise CorruptCheckpointError(f"no complete, verified step in {self.directory}:\n" +
                                     "\n".join(f"step {s}: {e}" for s, e in skipped))

    def _set_aside(self, step: int) -> None:
        if jax.process_index() == 0:
            dest = os.path.join(self.directory, REJECTED, str(step))
            n = 1
            while os.path.exists(dest):
                dest, n = os.path.join(self.directory, REJECTED, f"{step}-{n}"), n + 1
            os.makedirs(os.path.dirname(dest), exist_ok=True)
            os.replace(_step_dir(self.directory, step), dest)
        self._mngr.reload()

    def read_meta(self, step: int) -> dict[str, Any]:
        verify_step(self.directory, step, ("meta",))
        try:
            with quiet_orbax():
                r = self._mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
        except Exception as e:
            raise CheckpointError(f"checkpoint {_step_dir(self.directory, step)}/meta could not be "
                                  f"read ({checksums.short_error(e)})") from e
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


def read_meta_at(path: str) -> dict[str, Any]:
    """The meta item of a checkpoint directory's latest step, or of the step directory `path` (verified;
    CheckpointError naming the checkpoint when it is missing or cannot be read)."""
    directory, step = resolve_weights_path(path)
    ck = Checkpointer(directory, keep=10**6)
    try:
        return ck.read_meta(step)
    finally:
        ck.close()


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
