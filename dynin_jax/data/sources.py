"""The sources of a mixture: the mixture file ({source: weight}), and the episodes each source has under a
shard root (`SourceIndex`: episode lengths and where each episode lives), read from manifests without opening
an image. The rotation plans (rotation.py) and the pipeline (pipeline.py) start from these."""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Mapping, Sequence

import numpy as np

from dynin_jax.data.mcap_shards import ShardReader, list_shards
from dynin_jax.data.stats import load_stats
from dynin_jax.tokenizers.action import ActionStats

KINDS = ("transitions", "trajectories")
MANIFEST = "manifest.json"


class RotationError(ValueError):
    """A mixture or plan that cannot be made from the given sources."""


def read_mixture(path: str) -> dict[str, float]:
    """{source: weight} of a mixture file ({'sources': [{'name', 'weight'}]})."""
    with open(path) as f:
        try:
            doc = json.load(f)
        except json.JSONDecodeError as e:
            raise RotationError(f"mixture {path}: invalid JSON ({e})") from e
    try:
        return {str(m["name"]): float(m["weight"]) for m in doc["sources"]}
    except (KeyError, TypeError, ValueError) as e:
        raise RotationError(f"mixture {path}: expected {{'sources': [{{'name': ..., 'weight': ...}}]}} "
                            f"({type(e).__name__}: {e})") from e


@dataclasses.dataclass(frozen=True)
class SourceIndex:
    """Episodes of one source. steps: int64[E] RLDS steps per episode (T_a = steps - 1 transitions);
    shard: int32[E] index into shard_paths; local: int32[E] episode index inside that shard."""

    name: str
    weight: float
    steps: np.ndarray
    shard: np.ndarray
    local: np.ndarray
    shard_paths: tuple[str, ...] = ()

    def __post_init__(self):
        if self.weight < 0:
            raise RotationError(f"source {self.name!r}: weight {self.weight} must be >= 0")
        if not (len(self.steps) == len(self.shard) == len(self.local)):
            raise ValueError(f"source {self.name!r}: steps/shard/local lengths differ")

    @property
    def num_episodes(self) -> int:
        return len(self.steps)

    def usable(self, kind: str, horizon: int) -> np.ndarray:
        """int64[E] N per episode: transitions (T_a, 0 when T_a < horizon) or trajectories (0/1)."""
        t_a = np.asarray(self.steps, np.int64) - 1
        if kind == "transitions":
            return np.where(t_a >= horizon, t_a, 0)
        if kind == "trajectories":
            return (t_a >= 1).astype(np.int64)
        raise ValueError(f"kind={kind!r}; expected one of {KINDS}")


def load_mixture(mixture: "str | Mapping[str, float]", shard_root: str | None = None) -> dict[str, float]:
    """{source: weight} from a mixture file ({'sources': [{'name', 'weight'}]}) or a mapping. With
    `shard_root`, sources that have no converted shards there are dropped (and must not all be)."""
    if isinstance(mixture, str):
        weights = read_mixture(mixture)
    else:
        weights = {k: float(v) for k, v in mixture.items()}
    if shard_root is not None:
        present = {k: v for k, v in weights.items() if os.path.isdir(os.path.join(shard_root, k))}
        if not present:
            raise FileNotFoundError(f"none of the {len(weights)} mixture sources has shards under {shard_root} "
                                    f"(expected {shard_root}/<source>/; run python -m dynin_jax.data.convert)")
        weights = present
    return weights


def index_sources(shard_root: str, weights: Mapping[str, float]) -> list[SourceIndex]:
    """Episode counts of every source (from manifest.json; shards are opened only when it lacks them)."""
    out = []
    for name in sorted(weights):
        d = os.path.join(shard_root, name)
        paths, steps, shard, local = [], [], [], []
        man = os.path.join(d, MANIFEST)
        entries = None
        if os.path.exists(man):
            with open(man) as f:
                m = json.load(f)
            if all("episode_steps" in s for s in m.get("shards", [])):
                entries = [(os.path.join(d, s["file"]), s["episode_steps"]) for s in m["shards"]]
        if entries is None:
            entries = []
            for p in list_shards(d):
                with ShardReader(p) as sh:
                    entries.append((p, [e.num_steps for e in sh.episodes]))
        for i, (p, lens) in enumerate(entries):
            paths.append(p)
            steps += lens
            shard += [i] * len(lens)
            local += list(range(len(lens)))
        if not paths:
            raise FileNotFoundError(f"source {name!r}: no shards in {d}")
        out.append(SourceIndex(name, float(weights[name]), np.asarray(steps, np.int64),
                               np.asarray(shard, np.int32), np.asarray(local, np.int32), tuple(paths)))
    return out


def load_source_stats(shard_root: str, names: Sequence[str]) -> dict[str, ActionStats]:
    return {n: load_stats(os.path.join(shard_root, n)) for n in names}
