"""The accelerator-resident feed (data.feed='device'): every example in device memory, batches gathered there.

`DeviceFeed` keeps the `BatchFeed` contract (`batch(objective, micro_step, request)` is a pure function of the
seed and its arguments, so the data state is the micro-step counter) but the host only draws row indices:

    host:   rows int32[local_batch] = SampleBank.rows(objective, rng, n)    (rng as BatchFeed's: same draws)
            drop bool[local_batch]  = PO goal dropout (GoalDropoutFeed's draws)
    device: tokens = bank[rows]; attn_mask hides the goal span of dropped rows; action_norm, action_norm_valid

so the batch equals the host feed's for the same seed (tests/train/device_feed_test.py) while no example is
serialized or copied per request. The tables are replicated on every device of the mesh (small data only:
`SampleBank.nbytes` is checked against `max_bytes`); gathered batches come out sharded over the batch axes.
"""

from __future__ import annotations

import functools
from typing import Mapping

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec as P

from dynin_jax.train.sample_bank import SampleBank
from dynin_jax.objectives import LayoutSpec, Objective
from dynin_jax.train import sharding as sh
from dynin_jax.train.step import all_processes_agree

GOAL_DROPOUT_TAG = 0x60A1  # GoalDropoutFeed's stream tag: the same draws in both feeds
MAX_BANK_BYTES = 8 << 30


def goal_dropout_draws(seed: int, micro_step: int, request: int, n: int, rate: float) -> np.ndarray:
    """bool[n]: which PO examples of a request hide their goal span (the draws of data_feed.GoalDropoutFeed)."""
    rng = np.random.default_rng([seed, GOAL_DROPOUT_TAG, micro_step, request, jax.process_index()])
    return rng.uniform(size=n) < rate


class DeviceFeed:
    """SampleBank tables on the mesh; `batch(...)` -> dict of sharded jax arrays (BATCH_KEYS of the trainer)."""

    def __init__(self, bank: SampleBank, layouts: Mapping[Objective, LayoutSpec], mesh, *, global_batch: int,
                 seed: int, goal_dropout: float = 0.0, max_bytes: int = MAX_BANK_BYTES):
        if bank.nbytes > max_bytes:
            raise ValueError(f"data.feed='device': the serialized examples take {bank.nbytes / 2**30:.2f} GiB, "
                             f"more than the {max_bytes / 2**30:.1f} GiB this feed keeps per device; use "
                             "data.feed='host'")
        n = jax.process_count()
        if global_batch % n:
            raise ValueError(f"data.batch_size={global_batch} is not divisible by the {n} processes")
        self.bank, self.layouts, self.mesh = bank, dict(layouts), mesh
        self.local_batch, self.seed, self.goal_dropout = global_batch // n, int(seed), float(goal_dropout)
        replicated = NamedSharding(mesh, P())
        self.tables = {o: jax.device_put(bank.tokens[o], replicated) for o in bank.tokens}
        self.norms = {o: jax.device_put(bank.action_norm[o], replicated) for o in bank.action_norm}
        self._goal_start = {}
        po = self.layouts.get(Objective.PO)
        if self.goal_dropout > 0:
            if po is None or not po.has_span("goal_image_soi"):
                raise ValueError("objectives.po_goal_dropout > 0 needs layout.po_goal=True (a PO goal span)")
            self._goal_start = {"po": po.span("goal_image_soi").start}
        self._gather = {}

    @property
    def action_stats(self):
        return self.bank.sampler.stats

    @property
    def sensor_specs(self) -> dict:
        return self.bank.sampler.sensor_specs

    def refs(self, objective, micro_step: int, request: int) -> tuple[np.ndarray, np.ndarray]:
        """(rows int32[local_batch], drop bool[local_batch]) of one request, drawn on the host."""
        o = Objective.parse(objective).value
        rng = np.random.default_rng([self.seed, micro_step, request, jax.process_index()])
        rows = self.bank.rows(o, rng, self.local_batch)
        drop = np.zeros((self.local_batch,), bool)
        if o in self._goal_start:
            drop = goal_dropout_draws(self.seed, micro_step, request, self.local_batch, self.goal_dropout)
        return rows, drop

    def batch(self, objective, micro_step: int, request: int) -> dict[str, jax.Array]:
        o = Objective.parse(objective).value
        rows, drop = self.refs(o, micro_step, request)
        masked = bool(drop.any())
        if jax.process_count() > 1:  # one program for every process: a mask if any process hides a goal
            masked = not all_processes_agree(not masked)
        refs = sh.shard_batch({"rows": rows, "drop": drop}, self.mesh)
        return self._gather_fn(o, masked)(self.tables[o], self.norms[o], refs["rows"], refs["drop"])

    def _gather_fn(self, o: str, masked: bool):
        key = (o, masked)
        if key not in self._gather:
            layout = self.layouts[Objective.parse(o)]
            width = layout.span("action").length if layout.has_span("action") else 0
            self._gather[key] = jax.jit(functools.partial(
                _gather, objective=o, width=width, goal_start=self._goal_start.get(o), masked=masked),
                out_shardings=sh.batch_sharding(self.mesh))
        return self._gather[key]


def _gather(table, norms, rows, drop, *, objective: str, width: int, goal_start: int | None, masked: bool):
    tokens = table[rows]
    b = tokens.shape[0]
    out = {"tokens": tokens}
    if objective == "po":
        out["action_norm"] = norms[rows]
        out["action_norm_valid"] = jnp.ones((b,), bool)
    else:
        out["action_norm"] = jnp.zeros((b, width), jnp.float32)
        out["action_norm_valid"] = jnp.zeros((b,), bool)
    if masked:
        pos = jnp.arange(tokens.shape[1])
        out["attn_mask"] = ~(drop[:, None] & (pos[None, :] >= goal_start))
    return out
