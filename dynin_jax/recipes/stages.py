"""Resumable recipe units: an inputs record written when a unit starts, an atomic done marker listing its
outputs (relative path -> size) when it ends.

    unit = Unit(root, "train")
    status = unit.status(inputs)    # 'done' | 'resume' | 'fresh'; raises InputsConflict
    unit.begin(inputs)              # before work (records what the unit is computed from)
    unit.finish(inputs, outputs=[...paths], summary={...})

'done' needs the marker to parse, to carry the digest of the same inputs and every listed output to exist
with its recorded size (a truncated or deleted output, or a corrupt marker, makes the unit run again:
'resume' when the inputs record matches, so resumable work continues from where it stopped). Inputs that
differ from the recorded ones are an `InputsConflict` (the caller decides whether to restart).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from typing import Any, Iterable

import jax

from dynin_jax.io.files import atomic_json

INPUTS = "_inputs.json"
DONE = "_DONE.json"


class InputsConflict(RuntimeError):
    """A unit was started with other inputs than the ones asked for now."""


def canonical(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)


def digest(obj: Any) -> str:
    return hashlib.sha256(canonical(obj).encode()).hexdigest()[:16]


def write_json(path: str, obj: Any) -> str:
    """Atomic JSON write of a stage file (markers, inputs, summaries): sorted keys, flushed to disk."""
    return atomic_json(path, obj, fsync=True, indent=1, sort_keys=True, default=str)


def read_json(path: str) -> Any | None:
    """The parsed file, or None when missing or unreadable."""
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError):
        return None


def listing(root: str, paths: Iterable[str]) -> dict[str, int]:
    """{path relative to root: size} of files and of every file under the given directories."""
    out = {}
    for p in paths:
        p = os.path.join(root, p) if not os.path.isabs(p) else p
        if os.path.isdir(p):
            for d, _, files in os.walk(p):
                for f in files:
                    full = os.path.join(d, f)
                    out[os.path.relpath(full, root)] = os.path.getsize(full)
        elif os.path.exists(p):
            out[os.path.relpath(p, root)] = os.path.getsize(p)
        else:
            raise FileNotFoundError(f"output {p} of a finished unit does not exist")
    return out


def check_listing(root: str, files: dict[str, int]) -> list[str]:
    """Problems (missing / size changed) of a recorded listing; [] when all files are intact."""
    problems = []
    for rel, size in files.items():
        p = os.path.join(root, rel)
        if not os.path.exists(p):
            problems.append(f"{rel} is missing")
        elif os.path.getsize(p) != size:
            problems.append(f"{rel} has {os.path.getsize(p)} bytes, expected {size}")
    return problems


def diff_keys(a: Any, b: Any, prefix: str = "") -> list[str]:
    """Dotted keys where two JSON-like values differ."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b), key=str):
            out += diff_keys(a.get(k), b.get(k), f"{prefix}{k}.")
        return out
    return [] if canonical(a) == canonical(b) else [prefix.rstrip(".") or "(value)"]


class Unit:
    """One resumable piece of work whose files live under `root/<name>/` (markers inside it)."""

    def __init__(self, root: str, name: str, *, files_root: str | None = None):
        self.name = name
        self.dir = os.path.join(root, name)
        self.files_root = files_root or root  # listed outputs are relative to this

    @property
    def marker_path(self) -> str:
        return os.path.join(self.dir, DONE)

    @property
    def inputs_path(self) -> str:
        return os.path.join(self.dir, INPUTS)

    def marker(self) -> dict | None:
        m = read_json(self.marker_path)
        return m if isinstance(m, dict) and "inputs_digest" in m and "outputs" in m else None

    def problems(self, inputs: Any) -> list[str]:
        """Why the unit is not done for these inputs ([] when it is)."""
        m = self.marker()
        if m is None:
            return ["no readable done marker" if os.path.exists(self.marker_path) else "not finished"]
        if m["inputs_digest"] != digest(inputs):
            return ["inputs changed since it finished"]
        return check_listing(self.files_root, m["outputs"])

    def status(self, inputs: Any) -> str:
        if not self.problems(inputs):
            return "done"
        recorded = read_json(self.inputs_path)
        if recorded is None:
            return "fresh"
        if digest(recorded) != digest(inputs):
            keys = diff_keys(recorded, inputs)
            raise InputsConflict(f"{self.dir} was started with other inputs (differing: {', '.join(keys[:8])}); "
                                 f"use another --workdir or --restart {self.name.split('/')[0]}")
        return "resume"

    def begin(self, inputs: Any) -> None:
        if os.path.exists(self.marker_path):
            os.remove(self.marker_path)
        write_json(self.inputs_path, inputs)

    def finish(self, inputs: Any, outputs: Iterable[str] = (), summary: dict | None = None) -> dict:
        files = listing(self.files_root, outputs)
        marker = {"inputs_digest": digest(inputs), "outputs": files, "summary": summary or {},
                  "digest": digest({"outputs": files, "summary": _stable(summary or {})}),
                  "finished_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        write_json(self.marker_path, marker)
        return marker

    def clear(self) -> None:
        if os.path.isdir(self.dir):
            shutil.rmtree(self.dir)


def _stable(summary: dict) -> dict:
    """The summary without wall-clock fields (a rerun with equal results keeps the same digest)."""
    return {k: v for k, v in summary.items() if not (k.endswith("_s") or k.endswith("_at") or k == "wall")}


def device_label() -> str:
    """'gpu:NVIDIA H100 80GB HBM3 x1': the backend, the first device's kind and the device count (recorded
    with every stage's summary and invocation row)."""
    try:
        d = jax.devices()[0]
        return f"{jax.default_backend()}:{getattr(d, 'device_kind', str(d))} x{jax.device_count()}"
    except Exception:  # noqa: BLE001 - informational only
        return "unknown"
