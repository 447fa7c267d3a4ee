"""Grain input pipeline over MCAP shards: per-rank rotation records -> episodes -> per-objective samples
-> image decode -> resize / augment -> tokens -> fixed-layout batches.

    shard root (convert's OUT)  ->  sources.index_sources (episode counts from manifests, no image read)
    RotationPlan per objective kind  ->  RankStream per (objective, rank): position -> SampleRef
    SampleBuilder: SampleRef -> example dict of global token ids (the input of objectives.serialize):
        PO  image V_t, instruction, actions a[t:t+H] (tokens) + action_norm, goal_image V_T
        WM  image V_t, instruction, actions, next_image V_{t+H}
        GP  image V_0, instruction, goal_image V_T (terminal frame)
        TU  frames at tu_frames evenly spaced steps (first and last included), instruction
    ShardPipeline.batch(k): request k of the global request stream (`request_fn(k) -> (objective,
        batch index)`), local ranks' samples, `finalize(objective, examples)` (the trainer's collate)

A batch is a pure function of (seed, objective, batch index, rank), so the data state of a run is the
request counter: `get_state()` is `{'next_request': k}` and restoring rebuilds the Grain iterator at k
(`MapDataset[k:]`) with no replay. `iterator()` runs Grain with `threads` reader threads and, when
`workers > 0`, `mp_prefetch` worker processes (order is deterministic either way).

Image tokens come from a function parameter (`encode_images: uint8[K, S, S, 3] -> int32[K, n]`), e.g.
`ColorGridTokenizer.encode` until the learned vision tokenizer lands. With several cameras, each view's
tokens are concatenated (the layout's image span must hold n_cameras * n tokens).
"""

from __future__ import annotations

import collections
import dataclasses
import threading
import zlib
from typing import Any, Callable, Mapping, Sequence

import numpy as np
from absl import flags

from dynin_jax.data import images as image_codec
from dynin_jax.data.mcap_shards import ShardReader
from dynin_jax.data.rank_stream import RankStream, SampleRef
from dynin_jax.data.rotation import KIND_OF_OBJECTIVE, RotationPlan
from dynin_jax.data.sources import SourceIndex, index_sources, load_mixture, load_source_stats
from dynin_jax.data.transforms import REGISTRY_PATH, load_registry
from dynin_jax.tokenizers.action import ActionStats, normalize_with_stats, tokenize_with_stats
from dynin_jax.tokens import TokenSpace

OBJECTIVES = ("po", "wm", "gp", "tu")


def _tag(text: str) -> int:
    return zlib.crc32(text.encode())


# ---- samples ---------------------------------------------------------------------------------------
class _ReaderCache:
    """Open shard readers of this process (LRU), shared by all reader threads; dropped when pickled
    into a worker. An evicted reader is not closed here: a thread may still be reading it (readers
    are thread-safe and close their file when the last reference goes)."""

    def __init__(self, size: int = 64):
        self.size, self._r = size, collections.OrderedDict()
        self._lock = threading.Lock()

    def get(self, path: str) -> ShardReader:
        with self._lock:
            r = self._r.get(path)
            if r is None:
                r = self._r[path] = ShardReader(path)
                if len(self._r) > self.size:
                    self._r.popitem(last=False)
            else:
                self._r.move_to_end(path)
            return r

    def __getstate__(self):
        return {"size": self.size}

    def __setstate__(self, s):
        self.__init__(s["size"])


@dataclasses.dataclass
class SampleBuilder:
    """SampleRef -> example dict of global token ids (see module docstring)."""

    sources: Sequence[SourceIndex]
    stats: Mapping[str, ActionStats]
    encode_images: Callable[[np.ndarray], np.ndarray]
    encode_text: Callable[[str], Sequence[int]]
    space: TokenSpace
    num_bins: int
    horizon: int
    tu_frames: int
    image_size: int
    cameras: tuple[str, ...] = ("primary",)
    max_instruction_tokens: int | None = None
    augment: bool = False
    goal_for_po: bool = True
    zero_action_sources: frozenset = frozenset()

    def __post_init__(self):
        self._readers = _ReaderCache()
        self._text: dict[str, np.ndarray] = {}

    def reader(self, src: SourceIndex, episode: int) -> tuple[ShardReader, int]:
        return self._readers.get(src.shard_paths[int(src.shard[episode])]), int(src.local[episode])

    def _instruction(self, text: str) -> np.ndarray:
        ids = self._text.get(text)
        if ids is None:
            ids = np.asarray(self.encode_text(text), np.int32)
            if self.max_instruction_tokens is not None:
                ids = ids[:self.max_instruction_tokens]
            if ids.size == 0:
                raise ValueError(f"instruction {text!r} encodes to no tokens")
            if len(self._text) < 100_000:
                self._text[text] = ids
        return ids

    def _crop(self, rng: np.random.Generator) -> tuple[float, float, float] | None:
        if not self.augment:
            return None
        scale = float(np.sqrt(rng.uniform(0.81, 1.0)))  # area 0.81..1
        return scale, float(rng.uniform()), float(rng.uniform())

    def _images(self, sh: ShardReader, ep: int, steps: Sequence[int], crop) -> np.ndarray:
        """int32[len(steps), n_cameras * n] vision ids of the given steps."""
        S = self.image_size
        per_cam = []
        for role in self.cameras:
            imgs = []
            for img in sh.images(ep, role, steps, min_size=(S, S) if crop is None else None):
                if crop is not None:
                    scale, fy, fx = crop
                    h, w = img.shape[:2]
                    ch, cw = max(1, int(h * scale)), max(1, int(w * scale))
                    y, x = int(fy * (h - ch)), int(fx * (w - cw))
                    img = img[y:y + ch, x:x + cw]
                imgs.append(image_codec.resize(np.ascontiguousarray(img), (S, S)))
            per_cam.append(np.asarray(self.encode_images(np.stack(imgs)), np.int32))
        return np.concatenate(per_cam, axis=-1)

    def _start(self, src: SourceIndex, actions: np.ndarray, t: int) -> int:
        if src.name not in self.zero_action_sources:
            return t
        last = actions.shape[0] - 1 - self.horizon
        for k in range(last + 1):  # droid: skip all-zero-motion transitions (openvla zero_action_filter)
            tt = (t + k) % (last + 1)
            if np.any(np.abs(actions[tt, :6]) > 1e-5):
                return tt
        return t

    def build(self, objective: str, ref: SampleRef, rng: np.random.Generator) -> dict[str, np.ndarray]:
        src = self.sources[ref.source]
        sh, ep = self.reader(src, ref.episode)
        entry = sh.episodes[ep]
        T = entry.num_steps - 1  # transitions; frames 0..T
        out: dict[str, Any] = {"instruction": self._instruction(entry.instruction)}
        crop = self._crop(rng)
        if objective in ("po", "wm"):
            actions = sh.actions(ep)
            t = self._start(src, actions, ref.t)
            chunk = actions[t:t + self.horizon]
            if chunk.shape[0] != self.horizon:
                raise ValueError(f"{sh.path} episode {ep}: start {t} + horizon {self.horizon} > {T} transitions")
            st = self.stats[src.name]
            out["actions"] = tokenize_with_stats(chunk, st, self.num_bins, self.space)
            out["action_norm"] = normalize_with_stats(chunk, st).reshape(-1).astype(np.float32)
            if objective == "wm":
                v = self._images(sh, ep, [t, t + self.horizon], crop)
                out["image"], out["next_image"] = v[0], v[1]
            elif self.goal_for_po:
                v = self._images(sh, ep, [t, T], crop)
                out["image"], out["goal_image"] = v[0], v[1]
            else:
                out["image"] = self._images(sh, ep, [t], crop)[0]
        elif objective == "gp":
            v = self._images(sh, ep, [0, T], crop)
            out["image"], out["goal_image"] = v[0], v[1]
        elif objective == "tu":
            idx = np.linspace(0, T, self.tu_frames).round().astype(int)
            out["frames"] = self._images(sh, ep, [int(i) for i in idx], crop)
        else:
            raise ValueError(f"unknown objective {objective!r}; expected one of {OBJECTIVES}")
        return out


# ---- batches ----------------------------------------------------------------------------------------
class _RequestSource:
    """Grain random-access source: index k -> batch of request k."""

    def __init__(self, pipeline: "ShardPipeline", length: int):
        self.pipeline, self.length = pipeline, length

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, k: int):
        return self.pipeline.batch(int(k))


@dataclasses.dataclass
class ShardPipeline:
    """Per-process batches from the rotation streams of its local ranks.

    request_fn(k) -> (objective, batch index of that objective).
    finalize(objective, examples) -> the batch (e.g. serialize + collate); default: the example list.
    ranks: the data ranks this process serves (each contributes per_rank_batch examples).
    """

    builder: SampleBuilder
    plans: Mapping[str, RotationPlan]
    ranks: Sequence[int]
    num_ranks: int
    per_rank_batch: int
    seed: int
    request_fn: Callable[[int], tuple[str, int]]
    finalize: Callable[[str, list], Any] | None = None
    block: int = 1
    window: int = 4096
    threads: int = 0
    workers: int = 0
    prefetch: int = 2
    next_request: int = 0

    def __post_init__(self):
        self._streams: dict[tuple[str, int], RankStream] = {}
        self._streams_lock = threading.Lock()
        self._it = None
        self._it_pos = -1

    def stream(self, objective: str, rank: int) -> RankStream:
        key = (objective, rank)
        with self._streams_lock:  # Grain reader threads ask concurrently
            if key not in self._streams:
                plan = self.plans[KIND_OF_OBJECTIVE[objective]]
                self._streams[key] = RankStream(plan, rank, self.num_ranks, stream=f"{self.seed}:{objective}",
                                                block=self.block, window=self.window)
            return self._streams[key]

    def refs(self, objective: str, index: int) -> list[tuple[int, int, SampleRef]]:
        """[(rank, position, SampleRef)] of batch `index` of `objective` for this process."""
        b = self.per_rank_batch
        out = []
        for rank in self.ranks:
            s = self.stream(objective, rank)
            out += [(rank, p, s[p]) for p in range(index * b, (index + 1) * b)]
        return out

    def examples(self, objective: str, index: int) -> list[dict[str, np.ndarray]]:
        out = []
        for rank, p, ref in self.refs(objective, index):
            rng = np.random.default_rng([self.seed, _tag(objective), rank, p])
            out.append(self.builder.build(objective, ref, rng))
        return out

    def batch(self, k: int):
        objective, index = self.request_fn(k)
        ex = self.examples(objective, index)
        return ex if self.finalize is None else self.finalize(objective, ex)

    def data_state(self, objective: str, index: int) -> dict[str, dict[str, int]]:
        """Rotation position of each local rank at batch `index` of `objective` (for checkpoint meta)."""
        return {str(r): self.stream(objective, r).state(index * self.per_rank_batch) for r in self.ranks}

    # ---- Grain iteration ------------------------------------------------------------------------
    def get_state(self) -> dict[str, int]:
        return {"next_request": int(self.next_request)}

    def set_state(self, state: Mapping[str, int]) -> None:
        self.close()
        self.next_request = int(state["next_request"])

    def iterator(self, start: int = 0, length: int = 1 << 40):
        import grain
        ds = grain.MapDataset.source(_RequestSource(self, length))[start:]
        it_ds = ds.to_iter_dataset(grain.ReadOptions(num_threads=self.threads,
                                                     prefetch_buffer_size=max(self.prefetch, 1)))
        if self.workers > 0:
            _parse_absl_flags()
            it_ds = it_ds.mp_prefetch(grain.MultiprocessingOptions(num_workers=self.workers,
                                                                   per_worker_buffer_size=self.prefetch))
        return iter(it_ds)

    def next_batch(self, k: int | None = None):
        """Batch of request k (default: the next one) through the prefetching iterator; a k that is not
        the iterator's next position restarts the iterator there (resume, seek)."""
        k = self.next_request if k is None else int(k)
        if self._it is None or k != self._it_pos:
            self.close()
            self._it, self._it_pos = self.iterator(k), k
        out = next(self._it)
        self._it_pos = k + 1
        self.next_request = k + 1
        return out

    def close(self) -> None:
        it, self._it = self._it, None
        if it is not None and hasattr(it, "close"):
            it.close()

    def __getstate__(self):
        d = dict(self.__dict__)
        d["_it"], d["_it_pos"] = None, -1
        del d["_streams_lock"]
        return d

    def __setstate__(self, d):
        self.__dict__.update(d)
        self._streams_lock = threading.Lock()


def _parse_absl_flags() -> None:
    """mp_prefetch reads absl flags; outside absl.app.run they are unparsed (jax_stack.md §7)."""
    if not flags.FLAGS.is_parsed():
        flags.FLAGS.mark_as_parsed()


def build_pipeline(shard_root: str, mixture: "str | Mapping[str, float]", *, encode_images, encode_text,
                   space: TokenSpace, num_bins: int, horizon: int, tu_frames: int, image_size: int,
                   ranks: Sequence[int], num_ranks: int, per_rank_batch: int, seed: int,
                   request_fn: Callable[[int], tuple[str, int]], finalize=None, cameras=("primary",),
                   max_instruction_tokens=None, augment=False, goal_for_po=True, num_groups=8,
                   num_records=None, block=1, window=4096, threads=0, workers=0, prefetch=2,
                   registry_path: str | None = None) -> ShardPipeline:
    """Everything from a shard root and a mixture: indexes, statistics, plans, builder, pipeline."""
    weights = load_mixture(mixture, shard_root)
    sources = index_sources(shard_root, weights)
    stats = load_source_stats(shard_root, [s.name for s in sources])
    reg = load_registry(registry_path or REGISTRY_PATH)
    zero = frozenset(s.name for s in sources if s.name in reg and "zero_action_after_norm" in reg[s.name].filters)
    plans = {kind: RotationPlan.build(sources, kind, num_groups=num_groups, num_records=num_records,
                                      horizon=horizon if kind == "transitions" else 1, seed=seed)
             for kind in ("transitions", "trajectories")}
    builder = SampleBuilder(sources, stats, encode_images, encode_text, space, num_bins, horizon, tu_frames,
                            image_size, tuple(cameras), max_instruction_tokens, augment, goal_for_po, zero)
    return ShardPipeline(builder, plans, list(ranks), num_ranks, per_rank_batch, seed, request_fn, finalize,
                         block, window, threads, workers, prefetch)
