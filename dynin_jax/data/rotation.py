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
position alone (`RankStream.state` / `RankStream.position_of`) and never needs replay.

Here: the plan (steps 1-5, and the counts of 6). The sources it starts from (mixture, `SourceIndex`) are in
sources.py; `RankEpoch` / `RankStream`, which walk a plan position by position, in rank_stream.py.

Report: `python -m dynin_jax.data.rotation report --shards ROOT` (or `--registry-counts` for the
default mixture at registry sizes) prints the partition table and the group masses.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import zlib
from typing import Iterable, Sequence

import numpy as np

from dynin_jax.data.cli import fail
from dynin_jax.data.rank_stream import RankEpoch, RankStream, SampleRef, keyed_rng
from dynin_jax.data.shard_format import ShardError
from dynin_jax.data.sources import KINDS, RotationError, SourceIndex, index_sources, load_mixture, read_mixture
from dynin_jax.data.transforms import REGISTRY_PATH, TransformError, load_registry
from dynin_jax.io.names import did_you_mean

# re-exported: the plan's inputs (sources.py) and the streams that walk it (rank_stream.py)
__all__ = ["KINDS", "KIND_OF_OBJECTIVE", "RankEpoch", "RankStream", "Record", "RotationError", "RotationPlan",
           "SampleRef", "SourceIndex", "balance_groups", "main", "read_mixture", "registry_sources", "report"]

KIND_OF_OBJECTIVE = {"po": "transitions", "wm": "transitions", "tu": "trajectories", "gp": "trajectories"}
PAPER_STEPS_PER_TRAJECTORY = 65_217_081 / 1_332_985  # paper §4.1 totals (registry planning mode)


def _tag(text: str) -> int:
    return zlib.crc32(text.encode())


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
        rng = keyed_rng(seed, _tag("lanes"), _tag(kind))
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
        order = keyed_rng(self.seed, _tag(stream), _tag(self.kind), epoch, lane,
                          _tag("blocks")).permutation(len(blocks))
        mine = [blocks[i] for i in order[j::n_lane]]
        usable = self.usable()

        def cat(parts, dtype):
            return np.concatenate(parts).astype(dtype) if parts else np.zeros(0, dtype)

        src = cat([np.full(b - a, s) for s, a, b in mine], np.int64)
        ep = cat([np.arange(a, b) for _, a, b in mine], np.int64)
        n = cat([usable[s][a:b] for s, a, b in mine], np.int64)
        steps = cat([self.sources[s].steps[a:b] for s, a, b in mine], np.int64)
        w = cat([np.full(b - a, self.sources[s].weight) for s, a, b in mine], np.float64)
        u = keyed_rng(self.seed, _tag(stream), _tag(self.kind), epoch, rank, _tag("counts")).random(len(src))
        counts = np.floor(w * n + u).astype(np.int64) * (n > 0)
        keep = counts > 0
        src, ep, counts, steps = src[keep], ep[keep], counts[keep], steps[keep]
        return RankEpoch(epoch, rank, group, src, ep, counts, steps - 1 - self.horizon,
                         self.kind, window, (self.seed, _tag(stream), _tag(self.kind), epoch, rank))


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
