"""Metrics of a run: `workdir/metrics.jsonl` (one JSON row per logged step, always), TensorBoard (optional).

A resumed run replays the steps after its checkpoint and appends their rows again; `read_metrics`
(what plots and reports read) keeps one row per step: the one of the run that went on.
"""

from __future__ import annotations

import json
import logging
import os
import time
from typing import Any, Mapping

import numpy as np


def _scalar(v) -> float | int | str:
    if isinstance(v, (str, int)):
        return v
    return float(np.asarray(v))


class MetricsWriter:
    """Appends one JSON object per logged step to `workdir/metrics.jsonl`."""

    def __init__(self, workdir: str, *, tensorboard: bool = True):
        os.makedirs(workdir, exist_ok=True)
        self.path = os.path.join(workdir, "metrics.jsonl")
        self._f = open(self.path, "a", buffering=1)
        if self._f.tell() > 0:  # a kill may have cut the last row: start a new line, not glue onto it
            with open(self.path, "rb") as f:
                f.seek(-1, os.SEEK_END)
                if f.read(1) != b"\n":
                    self._f.write("\n")
        self._tb = None
        if tensorboard:
            try:
                from tensorboardX import SummaryWriter
                self._tb = SummaryWriter(os.path.join(workdir, "tb"))
            except ImportError:  # optional sink
                self._tb = None

    def write(self, step: int, metrics: Mapping[str, Any]) -> dict[str, Any]:
        row = {"step": int(step), "time": time.time(), **{k: _scalar(v) for k, v in metrics.items()}}
        self._f.write(json.dumps(row) + "\n")
        if self._tb is not None:
            for k, v in row.items():
                if k not in ("step", "time") and isinstance(v, (int, float)):
                    self._tb.add_scalar(k, v, step)
        return row

    def close(self):
        self._f.close()
        if self._tb is not None:
            self._tb.close()


def read_metrics(path: str, *, missing_ok: bool = False) -> list[dict[str, Any]]:
    """The rows of a metrics.jsonl, one per step (`one_row_per_step`). A line that is not JSON (a row
    cut by a kill) is skipped with a warning naming the file and line. `missing_ok`: no file, no rows
    (reports of runs that logged nothing yet); else FileNotFoundError."""
    rows = []
    if missing_ok and not os.path.exists(path):
        return rows
    with open(path) as f:
        for n, line in enumerate(f, 1):
            if line.strip():
                try:
                    rows.append(json.loads(line))
                except ValueError:
                    logging.getLogger("dynin_jax.train").warning("%s:%d is not a JSON row (cut by a kill?); "
                                                                 "skipped", path, n)
    return one_row_per_step(rows)


def one_row_per_step(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Rows in file order -> one row per step, steps increasing. A row for step s supersedes every
    earlier row for a step >= s: those were logged after the checkpoint a resume restarted from, and
    the resumed run replaced them. Rows without a step (MetricsWriter writes none) are dropped."""
    kept: list[dict[str, Any]] = []
    for row in rows:
        if row.get("step") is None:
            continue
        while kept and kept[-1]["step"] >= row["step"]:
            kept.pop()
        kept.append(row)
    return kept
