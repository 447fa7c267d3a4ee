"""Balanced distributed rotation (paper §4.2 "Balanced distributed rotation", SPEC §6).

For one objective kind ("transitions" for PO/WM, "trajectories" for TU/GP):

1. mass  mu_i = w_i * N_i  (N_i: usable transitions or trajectories of source i).
2. virtual partitions: a source heavier than `cap` is cut into ceil(mu_i / cap) contiguous episode
   ranges of near-equal mass; `cap` is set from `num_records` (the paper: 99 records from 48 sources)
   or from `parts_per_group` (cap = total / (G * parts_per_group)).
3. the records are balanced into G groups (largest first into the lightest group, then pairwise
   moves/swaps between the heaviest and the lightest group while the spread shrinks; if the spread is
   still above `tolerance`, the tail of a record of the heaviest group moves to the lightest one).
4. rank r -> lane r mod G (lanes = min(G, ranks)); lane l visits group sigma[(pi[l] + e) mod G] at
   virtual epoch e: a Latin square, so every epoch covers every group once across the G lanes and
   every lane covers all groups in G epochs.
5. the group's episodes are cut into blocks ("record shards"), permuted by (seed, epoch, lane), and
   dealt to the ranks of the lane: block b goes to the lane's rank b mod R_l (disjoint).
6. each episode then yields floor(w_i * n_e + u) samples (n_e its transitions or 1; u uniform), PO/WM
   starts stratified over the episode; samples are shuffled inside windows of `window` positions.

Everything is a pure function of (seed, epoch, rank, position), so a stream resumes mid-epoch from its
position alone (`RankStream.state` / `RankStream.from_state`) and never needs replay.

Report: `python -m dynin_jax.data.rotation report --shards ROOT` (or `--registry-counts` for the
default mixture at registry sizes) prints the partition table and the group masses.
"""

from __future__ import annotations

import argparse
import bisect
import dataclasses
import json
import os
import sys
import threading
import zlib
from typing import Iterable, Sequence

import numpy as np

from dynin_jax.data.cli import fail
from dynin_jax.data.shard_format import ShardError
from dynin_jax.data.transforms import REGISTRY_PATH, TransformError, load_registry
from dynin_jax.io.names import did_you_mean

KINDS = ("transitions", "trajectories")
KIND_OF_OBJECTIVE = {"po": "transitions", "wm": "transitions", "tu": "trajectories", "gp": "trajectories"}
PAPER_STEPS_PER_TRAJECTORY = 65_217_081 / 1_332_985  # paper §4.1 totals (registry planning mode)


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


def _rng(*key) -> np.random.Generator:
    return np.random.default_rng([int(k) & 0xFFFFFFFF for k in key])


def _tag(text: str) -> int:
    return zlib.crc32(text.encode())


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


@dataclasses.dataclass(frozen=True)
class Record:
    """A virtual partition: episodes [start, stop) of source `source` (index into the plan's sources)."""

    rid: int
    source: int
    part: int
    parts: int
    start: int
    stop: int
    mass: float


@dataclasses.dataclass(frozen=True)
class SampleRef:
    """One sample: episode `episode` of source index `source`, start step `t` (0 for trajectories)."""

    source: int
    episode: int
    t: int


def balance_groups(masses: Sequence[float], num_groups: int, max_iters: int = 10_000) -> list[list[int]]:
    """Partition item indices into `num_groups` groups of near-equal total mass."""
    m = np.asarray(masses, np.float64)
    groups: list[list[int]] = [[] for _ in range(num_groups)]
    load = np.zeros(num_groups)
    for i in np.argsort(-m, kind="stable"):
        g = int(np.argmin(load))
        groups[g].append(int(i))
        load[g] += m[i]
    for _ in range(max_iters):
        h, lo = int(np.argmax(load)), int(np.argmin(load))
        gap = load[h] - load[lo]
        if gap <= 0:
            break
        best, best_gap = None, gap
        for a in groups[h]:  # move a: new spread of the pair is |gap - 2 m_a|
            if abs(gap - 2 * m[a]) < best_gap - 1e-12:
                best, best_gap = (a, None), abs(gap - 2 * m[a])
            for b in groups[lo]:
                d = m[a] - m[b]
                if 0 < d and abs(gap - 2 * d) < best_gap - 1e-12:
                    best, best_gap = (a, b), abs(gap - 2 * d)
        if best is None:
            break
        a, b = best
        groups[h].remove(a)
        groups[lo].append(a)
        load[h] -= m[a]
        load[lo] += m[a]
        if b is not None:
            groups[lo].remove(b)
            groups[h].append(b)
            load[lo] -= m[b]
            load[h] += m[b]
    return [sorted(g) for g in groups]


def _split(masses: np.ndarray, parts: int) -> list[tuple[int, int]]:
    """Contiguous [start, stop) ranges of near-equal mass covering all episodes (empty ranges dropped)."""
    cum = np.concatenate([[0.0], np.cumsum(masses)])
    cuts = [0] + [int(np.searchsorted(cum, cum[-1] * k / parts, side="left")) for k in range(1, parts)] + [
        len(masses)]
    cuts = sorted(set(min(max(c, 0), len(masses)) for c in cuts))
    return [(a, b) for a, b in zip(cuts[:-1], cuts[1:]) if b > a]


def _split_to_balance(records: list[Record], groups: list[list[int]], per_ep: list[np.ndarray],
                      tolerance: float, max_splits: int = 1000) -> tuple[list[Record], list[list[int]]]:
    """While the heaviest and lightest groups differ by more than `tolerance` x mean, move the tail of a
    multi-episode record of the heaviest group (about half the gap) into the lightest group."""
    records = list(records)
    groups = [list(g) for g in groups]
    for _ in range(max_splits):
        load = np.array([sum(records[r].mass for r in g) for g in groups])
        h, lo = int(np.argmax(load)), int(np.argmin(load))
        gap = load[h] - load[lo]
        if gap <= tolerance * load.mean():
            break
        best = None
        for rid in groups[h]:
            r = records[rid]
            if r.stop - r.start < 2:
                continue
            m = per_ep[r.source][r.start:r.stop]
            tail = np.cumsum(m[::-1])[:-1]  # mass of the last k episodes, k = 1 .. n-1
            k = int(np.argmin(np.abs(tail - gap / 2)))
            err = abs(tail[k] - gap / 2)
            if tail[k] > 0 and tail[k] < gap and (best is None or err < best[0]):
                best = (err, rid, r.stop - (k + 1), float(tail[k]))
        if best is None:
            break
        _, rid, cut, moved = best
        r = records[rid]
        records[rid] = dataclasses.replace(r, stop=cut, mass=r.mass - moved)
        records.append(dataclasses.replace(r, rid=len(records), start=cut, mass=moved))
        groups[lo].append(len(records) - 1)
    # renumber parts per source in episode order
    by_source: dict[int, list[int]] = {}
    for r in sorted(records, key=lambda r: (r.source, r.start)):
        by_source.setdefault(r.source, []).append(r.rid)
    for rids in by_source.values():
        for k, rid in enumerate(rids):
            records[rid] = dataclasses.replace(records[rid], part=k, parts=len(rids))
    return records, [sorted(g) for g in groups]


@dataclasses.dataclass
class RotationPlan:
    """Records, groups and lane orders of one objective kind."""

    sources: list[SourceIndex]
    kind: str
    horizon: int
    records: list[Record]
    groups: list[list[int]]
    seed: int
    sigma: tuple[int, ...]
    pi: tuple[int, ...]

    @classmethod
    def build(cls, sources: Sequence[SourceIndex], kind: str, *, num_groups: int = 8,
              num_records: int | None = None, parts_per_group: int = 4, horizon: int = 1,
              seed: int = 0, tolerance: float = 0.01) -> "RotationPlan":
        if kind not in KINDS:
            raise ValueError(f"kind={kind!r}; expected one of {KINDS}")
        sources = list(sources)
        per_ep = [s.usable(kind, horizon) * s.weight for s in sources]
        mu = np.array([float(p.sum()) for p in per_ep])
        total = float(mu.sum())
        if total <= 0:
            raise RotationError(f"no {kind} with mass > 0 in {len(sources)} sources (weights x counts all 0)")
        usable_eps = [int((s.usable(kind, horizon) > 0).sum()) for s in sources]

        def count(cap):
            return sum(min(max(1, int(np.ceil(m / cap))), max(u, 1)) for m, u in zip(mu, usable_eps) if m > 0)

        if num_records is not None:
            lo, hi = total / (10 * num_records + 1), total
            for _ in range(100):  # the largest record count <= num_records
                mid = (lo + hi) / 2
                lo, hi = (lo, mid) if count(mid) <= num_records else (mid, hi)
            cap = hi
        else:
            cap = total / (num_groups * parts_per_group)
        records: list[Record] = []
        for si, (s, m) in enumerate(zip(sources, per_ep)):
            if mu[si] <= 0:
                continue
            parts = min(max(1, int(np.ceil(mu[si] / cap))), max(usable_eps[si], 1))
            ranges = _split(m, parts)
            for k, (a, b) in enumerate(ranges):
                records.append(Record(len(records), si, k, len(ranges), a, b, float(m[a:b].sum())))
        groups = balance_groups([r.mass for r in records], num_groups)
        records, groups = _split_to_balance(records, groups, per_ep, tolerance)
        rng = _rng(seed, _tag("lanes"), _tag(kind))
        return cls(sources, kind, horizon, records, groups, seed, tuple(int(x) for x in rng.permutation(num_groups)),
                   tuple(int(x) for x in rng.permutation(num_groups)))

    @property
    def num_groups(self) -> int:
        return len(self.groups)

    def group_masses(self) -> np.ndarray:
        return np.array([sum(self.records[r].mass for r in g) for g in self.groups])

    def imbalance(self) -> float:
        """max |group mass - mean| / mean."""
        m = self.group_masses()
        return float(np.max(np.abs(m - m.mean())) / m.mean())

    def usable(self) -> list[np.ndarray]:
        if not hasattr(self, "_usable"):
            self._usable = [s.usable(self.kind, self.horizon) for s in self.sources]
        return self._usable

    def lane_group(self, lane: int, epoch: int) -> int:
        """The group lane `lane` visits at virtual epoch `epoch` (Latin square over lanes x epochs)."""
        G = self.num_groups
        return self.sigma[(self.pi[lane % G] + epoch) % G]

    @staticmethod
    def lane_of(rank: int, num_ranks: int, num_groups: int) -> tuple[int, int, int]:
        """(lane, index within the lane, ranks in the lane)."""
        if not 0 <= rank < num_ranks:
            raise ValueError(f"rank={rank} outside [0, num_ranks={num_ranks})")
        lane = rank % num_groups
        return lane, rank // num_groups, len(range(lane, num_ranks, num_groups))

    def group_blocks(self, group: int, block: int) -> list[tuple[int, int, int]]:
        """(source, start, stop) episode blocks of a group's records."""
        out = []
        for rid in self.groups[group]:
            r = self.records[rid]
            out += [(r.source, a, min(a + block, r.stop)) for a in range(r.start, r.stop, block)]
        return out

    def rank_epoch(self, epoch: int, rank: int, num_ranks: int, *, stream: str = "", block: int = 1,
                   window: int = 4096) -> "RankEpoch":
        lane, j, n_lane = self.lane_of(rank, num_ranks, self.num_groups)
        group = self.lane_group(lane, epoch)
        blocks = self.group_blocks(group, block)
        order = _rng(self.seed, _tag(stream), _tag(self.kind), epoch, lane, _tag("blocks")).permutation(len(blocks))
        mine = [blocks[i] for i in order[j::n_lane]]
        usable = self.usable()

        def cat(parts, dtype):
            return np.concatenate(parts).astype(dtype) if parts else np.zeros(0, dtype)

        src = cat([np.full(b - a, s) for s, a, b in mine], np.int64)
        ep = cat([np.arange(a, b) for _, a, b in mine], np.int64)
        n = cat([usable[s][a:b] for s, a, b in mine], np.int64)
        steps = cat([self.sources[s].steps[a:b] for s, a, b in mine], np.int64)
        w = cat([np.full(b - a, self.sources[s].weight) for s, a, b in mine], np.float64)
        u = _rng(self.seed, _tag(stream), _tag(self.kind), epoch, rank, _tag("counts")).random(len(src))
        counts = np.floor(w * n + u).astype(np.int64) * (n > 0)
        keep = counts > 0
        src, ep, counts, steps = src[keep], ep[keep], counts[keep], steps[keep]
        return RankEpoch(epoch, rank, group, src, ep, counts, steps - 1 - self.horizon,
                         self.kind, window, (self.seed, _tag(stream), _tag(self.kind), epoch, rank))


@dataclasses.dataclass
class RankEpoch:
    """The samples of one rank in one virtual epoch: episode-major, shuffled inside windows.

    last_start: int64[n] the largest valid start step per episode (T_a - horizon; transitions)."""

    epoch: int
    rank: int
    group: int
    source: np.ndarray
    episode: np.ndarray
    counts: np.ndarray
    last_start: np.ndarray
    kind: str
    window: int
    key: tuple

    def __post_init__(self):
        self.cum = np.concatenate([[0], np.cumsum(self.counts)]).astype(np.int64)
        self._win: tuple[int, np.ndarray, np.ndarray] | None = None

    def __len__(self) -> int:
        return int(self.cum[-1])

    def _window(self, b: int):
        win = self._win  # one read: another thread may swap the cached window meanwhile
        if win is None or win[0] != b:
            size = min(self.window, len(self) - b * self.window)
            rng = _rng(*self.key, b)
            win = self._win = (b, rng.permutation(size), rng.random(size))
        return win

    def __getitem__(self, p: int) -> SampleRef:
        if not 0 <= p < len(self):
            raise IndexError(f"position {p} outside epoch {self.epoch} of rank {self.rank} (length {len(self)})")
        b, o = divmod(p, self.window)
        _, perm, u = self._window(b)
        q = b * self.window + int(perm[o])
        i = int(np.searchsorted(self.cum, q, side="right") - 1)
        k = q - int(self.cum[i])
        t = 0
        if self.kind == "transitions":  # stratified: the k-th of c samples falls in the k-th stratum
            c, n = int(self.counts[i]), int(self.last_start[i]) + 1
            t = min(n - 1, int((k + u[o]) * n / c))
        return SampleRef(int(self.source[i]), int(self.episode[i]), t)


class RankStream:
    """The endless sample stream of one rank: virtual epochs back to back; position -> SampleRef."""

    def __init__(self, plan: RotationPlan, rank: int, num_ranks: int, *, stream: str = "", block: int = 1,
                 window: int = 4096, cache: int = 2):
        RotationPlan.lane_of(rank, num_ranks, plan.num_groups)
        self.plan, self.rank, self.num_ranks = plan, rank, num_ranks
        self.stream, self.block, self.window, self.cache = stream, block, window, cache
        self._starts = [0]  # start position of epoch e = _starts[e]
        self._epochs: dict[int, RankEpoch] = {}
        self._lock = threading.RLock()  # Grain reader threads share one stream

    def __getstate__(self):
        d = dict(self.__dict__)
        del d["_lock"]
        return d

    def __setstate__(self, d):
        self.__dict__.update(d)
        self._lock = threading.RLock()

    def epoch(self, e: int) -> RankEpoch:
        with self._lock:
            ep = self._epochs.get(e)
            if ep is None:
                if len(self._epochs) >= self.cache:
                    self._epochs.pop(min(self._epochs))
                ep = self._epochs[e] = self.plan.rank_epoch(e, self.rank, self.num_ranks, stream=self.stream,
                                                            block=self.block, window=self.window)
            return ep

    def _extend_to(self, position: int) -> None:
        with self._lock:
            self._extend_locked(position)

    def _extend_locked(self, position: int) -> None:
        empty = 0
        while self._starts[-1] <= position:
            n = len(self.epoch(len(self._starts) - 1))
            empty = empty + 1 if n == 0 else 0
            if empty > 2 * self.plan.num_groups:
                raise ValueError(f"rank {self.rank} of {self.num_ranks} gets no samples in "
                                 f"{empty} consecutive epochs: too many ranks for the data?")
            self._starts.append(self._starts[-1] + n)

    def state(self, position: int) -> dict[str, int]:
        """{'epoch', 'offset', 'position'}: where `position` falls (small, JSON-able)."""
        self._extend_to(position)
        e = bisect.bisect_right(self._starts, position) - 1
        return {"epoch": e, "offset": position - self._starts[e], "position": position}

    def position_of(self, state: dict[str, int]) -> int:
        """Inverse of `state` (resume from a stored {'epoch', 'offset'})."""
        e, off = int(state["epoch"]), int(state["offset"])
        self._extend_to(self._starts[-1])
        while len(self._starts) <= e + 1:
            self._extend_to(self._starts[-1])
        if off >= self._starts[e + 1] - self._starts[e]:
            raise ValueError(f"offset {off} beyond epoch {e} of rank {self.rank}")
        return self._starts[e] + off

    def __getitem__(self, position: int) -> SampleRef:
        s = self.state(position)
        return self.epoch(s["epoch"])[s["offset"]]


# ---- report -------------------------------------------------------------------------------------
def report(plan: RotationPlan, num_ranks: int) -> str:
    lines = [f"kind={plan.kind} sources={sum(1 for s in plan.sources if s.weight > 0)} "
             f"records={len(plan.records)} groups={plan.num_groups} ranks={num_ranks} "
             f"lanes={min(plan.num_groups, num_ranks)}", "",
             f"{'rec':>4} {'group':>5} {'source':<60} {'part':>7} {'episodes':>9} {'mass':>14}"]
    group_of = {rid: g for g, rs in enumerate(plan.groups) for rid in rs}
    for r in sorted(plan.records, key=lambda r: (group_of[r.rid], -r.mass)):
        lines.append(f"{r.rid:>4} {group_of[r.rid]:>5} {plan.sources[r.source].name[:60]:<60} "
                     f"{r.part + 1:>3}/{r.parts:<3} {r.stop - r.start:>9} {r.mass:>14.1f}")
    m = plan.group_masses()
    lines += ["", "group masses: " + ", ".join(f"{g}: {x:.1f}" for g, x in enumerate(m)),
              f"mean {m.mean():.1f}; max deviation {100 * plan.imbalance():.2f}%", "lane orders (epoch 0..G-1):"]
    for lane in range(min(plan.num_groups, num_ranks)):
        lines.append(f"  lane {lane}: " + " ".join(str(plan.lane_group(lane, e)) for e in range(plan.num_groups)))
    return "\n".join(lines)


def registry_sources(mixture_path: str, registry_path: str, kind: str) -> list[SourceIndex]:
    """Planning mode: sources at registry sizes, episodes of the paper's mean length (an estimate)."""
    reg = load_registry(registry_path)
    out = []
    steps = int(round(PAPER_STEPS_PER_TRAJECTORY)) + 1
    for name, weight in read_mixture(mixture_path).items():
        if name not in reg:
            raise RotationError(f"mixture {mixture_path}: source {name!r} is not in the registry {registry_path}"
                                + did_you_mean(name, reg, cutoff=0.6))
        n = int(reg[name].train_episodes or 0)
        out.append(SourceIndex(name, weight, np.full(n, steps, np.int64), np.zeros(n, np.int32),
                               np.arange(n, dtype=np.int32)))
    return out


def main(argv: Iterable[str] | None = None) -> int:
    """Prints the plan; bad arguments or data end with one line `prog: error: ...` and rc 2."""
    from dynin_jax.data.pipeline import index_sources, load_mixture  # pipeline imports this module
    default_mix = os.path.join(os.path.dirname(REGISTRY_PATH), "stage1_mixture.json")
    p = argparse.ArgumentParser(prog="python -m dynin_jax.data.rotation")
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("report", help="print the partition table and group masses")
    src = r.add_mutually_exclusive_group(required=True)
    src.add_argument("--shards", help="root of converted MCAP sources (OUT of dynin_jax.data.convert)")
    src.add_argument("--registry-counts", action="store_true",
                     help="plan from registry episode counts (mean paper episode length)")
    r.add_argument("--mixture", default=default_mix)
    r.add_argument("--registry", default=REGISTRY_PATH)
    r.add_argument("--objective", default="po", choices=sorted(KIND_OF_OBJECTIVE))
    r.add_argument("--ranks", type=int, default=32)
    r.add_argument("--groups", type=int, default=8)
    r.add_argument("--records", type=int, default=99, help="target number of partition records (0: parts_per_group)")
    r.add_argument("--horizon", type=int, default=5)
    r.add_argument("--seed", type=int, default=0)
    a = p.parse_args(list(argv) if argv is not None else None)
    for flag, value, low in (("--ranks", a.ranks, 1), ("--groups", a.groups, 1), ("--records", a.records, 0),
                             ("--horizon", a.horizon, 1)):
        if value < low:
            fail(p, f"{flag} must be >= {low}, got {value}")
    for flag, path in (("--mixture", a.mixture), ("--registry", a.registry)):
        if not os.path.isfile(path):
            fail(p, f"{flag} {path} does not exist")
    if a.shards is not None and not os.path.isdir(a.shards):
        fail(p, f"--shards {a.shards} is not a directory")
    kind = KIND_OF_OBJECTIVE[a.objective]
    try:
        if a.registry_counts:
            sources = registry_sources(a.mixture, a.registry, kind)
        else:
            sources = index_sources(a.shards, load_mixture(a.mixture, a.shards))
        plan = RotationPlan.build(sources, kind, num_groups=a.groups, num_records=a.records or None,
                                  horizon=a.horizon if kind == "transitions" else 1, seed=a.seed)
    except (FileNotFoundError, RotationError, ShardError, TransformError) as e:
        fail(p, e)
    print(report(plan, a.ranks))
    return 0


if __name__ == "__main__":  # run the importable module's main: pipeline's errors are its classes, not __main__'s
    from dynin_jax.data import rotation
    sys.exit(rotation.main())
