"""Walking a rotation plan (rotation.py): the samples of one rank, epoch by epoch, as positions.

`RankEpoch` holds one rank's samples of one virtual epoch (episode-major, shuffled inside windows; PO/WM
start steps stratified over the episode); `RankStream` puts the epochs back to back, so the sample at position
p is a pure function of (plan, stream name, rank, p) and a stream resumes from `{'epoch', 'offset'}` alone.
"""

from __future__ import annotations

import bisect
import dataclasses
import threading

import numpy as np


def keyed_rng(*key) -> np.random.Generator:
    """A numpy Generator seeded by a tuple of integers (each taken mod 2**32)."""
    return np.random.default_rng([int(k) & 0xFFFFFFFF for k in key])


@dataclasses.dataclass(frozen=True)
class SampleRef:
    """One sample: episode `episode` of source index `source`, start step `t` (0 for trajectories)."""

    source: int
    episode: int
    t: int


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
            rng = keyed_rng(*self.key, b)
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
    """The endless sample stream of one rank: virtual epochs back to back; position -> SampleRef.

    plan: the objective kind's `rotation.RotationPlan` (its `rank_epoch(e, rank, num_ranks, ...)` makes epoch e)."""

    def __init__(self, plan, rank: int, num_ranks: int, *, stream: str = "", block: int = 1,
                 window: int = 4096, cache: int = 2):
        plan.lane_of(rank, num_ranks, plan.num_groups)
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
