"""Episodes -> per-objective examples (dicts of global token ids), the input of `objectives.serialize`.

Tokenization happens once per episode (`TokenizedEpisode`); drawing an example is then a cheap
index into arrays. Sampling is deterministic from a numpy Generator, so a (seed, micro-step,
request) triple names one batch exactly (resumable data state).
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Sequence

import numpy as np

from dynin_jax.data.episodes import Episode
from dynin_jax.tokenizers.action import ActionStats, normalize_with_stats, tokenize_with_stats
from dynin_jax.tokenizers.sensor import SensorSpec, tokenize_sensor
from dynin_jax.tokens import TokenSpace

OBJECTIVES = ("po", "wm", "gp", "tu")


@dataclasses.dataclass(frozen=True)
class TokenizedEpisode:
    """image_tokens int32[T+1, n]; instruction int32[k] (no BOS/EOS); actions float32[T, d];
    proprio float32[T+1, p] (robot state at each frame) or None."""

    image_tokens: np.ndarray
    instruction: np.ndarray
    actions: np.ndarray
    source: str
    proprio: np.ndarray | None = None


PROPRIO_SPAN = "sensor0"  # the PO sensor window that carries proprioception (sensor type 0)


def proprio_spec(episodes: Sequence[TokenizedEpisode], num_bins: int) -> SensorSpec:
    """q01 / q99 bounds of every frame's proprio over the episodes: the tokenizer of the PO proprio window."""
    missing = [i for i, e in enumerate(episodes) if e.proprio is None]
    if missing:
        raise ValueError(f"data.proprio_bins > 0 but episodes {missing[:5]} carry no proprio (the shards store "
                         "no robot state)")
    return SensorSpec.from_data("proprio", 0, num_bins, np.concatenate([e.proprio for e in episodes]))


def tokenize_episode(ep: Episode, encode_images: Callable[[np.ndarray], np.ndarray],
                     encode_text: Callable[[str], Sequence[int]]) -> TokenizedEpisode:
    ids = np.asarray(encode_text(ep.instruction), np.int32)
    if ids.size == 0:
        raise ValueError(f"instruction {ep.instruction!r} of source {ep.source} encodes to no tokens")
    return TokenizedEpisode(image_tokens=np.asarray(encode_images(ep.images), np.int32),
                            instruction=ids, actions=ep.actions.astype(np.float32), source=ep.source,
                            proprio=None if ep.proprio is None else ep.proprio.astype(np.float32))


@dataclasses.dataclass
class ExampleSampler:
    """Draws objective examples from tokenized episodes.

    horizon: action chunk length H (chunk tokens = H * action_dim, time-major).
    stats: per-source action statistics (a single entry "*" applies to every source).
    proprio: the tokenizer of the robot state at the chunk's first frame, shown to PO as `sensor0`; None = none.
    World Modeling targets the frame after the whole chunk has been executed (t + H): the chunk is
    the action that produces it.
    """

    episodes: Sequence[TokenizedEpisode]
    stats: dict[str, ActionStats]
    space: TokenSpace
    num_bins: int
    horizon: int
    tu_frames: int
    proprio: SensorSpec | None = None

    def __post_init__(self):
        if not self.episodes:
            raise ValueError("ExampleSampler needs at least one episode")
        short = [i for i, e in enumerate(self.episodes) if e.actions.shape[0] < self.horizon]
        if short:
            raise ValueError(f"episodes {short[:5]} have fewer steps than the action horizon "
                             f"{self.horizon}")

    def _stats(self, source: str) -> ActionStats:
        if source in self.stats:
            return self.stats[source]
        if "*" in self.stats:
            return self.stats["*"]
        raise ValueError(f"no action statistics for source {source!r}; have {sorted(self.stats)}")

    def _chunk(self, ep: TokenizedEpisode, t: int):
        chunk = ep.actions[t:t + self.horizon]
        st = self._stats(ep.source)
        return (tokenize_with_stats(chunk, st, self.num_bins, self.space),
                normalize_with_stats(chunk, st).reshape(-1).astype(np.float32))

    def draw(self, objective: str, rng: np.random.Generator) -> tuple[int, int]:
        """(episode, start t) of one example: episode uniform, then t uniform over the chunk starts (PO/WM;
        t = 0 for GP/TU). `sample` is `example(objective, *draw(objective, rng))`."""
        if objective not in OBJECTIVES:
            raise ValueError(f"unknown objective {objective!r}; expected one of {OBJECTIVES}")
        e = int(rng.integers(len(self.episodes)))
        if objective not in ("po", "wm"):
            return e, 0
        return e, int(rng.integers(self.num_starts(e)))

    @property
    def sensor_specs(self) -> dict[str, SensorSpec]:
        """{PO sensor span: its tokenizer} (stored with a checkpoint for the policy)."""
        return {PROPRIO_SPAN: self.proprio} if self.proprio is not None else {}

    def num_starts(self, episode: int) -> int:
        """Chunk starts t of PO/WM examples in an episode: 0 .. T - H."""
        return self.episodes[episode].actions.shape[0] - self.horizon + 1

    def example(self, objective: str, episode: int, t: int = 0) -> dict[str, np.ndarray]:
        """The example of (episode, t): see the module docstring of objectives.serialize for its keys."""
        ep = self.episodes[episode]
        steps = ep.actions.shape[0]
        out = {"instruction": ep.instruction}
        if objective in ("po", "wm"):
            out["image"] = ep.image_tokens[t]
            out["actions"], out["action_norm"] = self._chunk(ep, t)
            if objective == "po" and self.proprio is not None:
                out[PROPRIO_SPAN] = tokenize_sensor(ep.proprio[t][None], self.proprio, self.space)
            if objective == "wm":
                out["next_image"] = ep.image_tokens[t + self.horizon]
            out["goal_image"] = ep.image_tokens[-1]
        elif objective == "gp":
            out["image"] = ep.image_tokens[0]
            out["goal_image"] = ep.image_tokens[-1]
        else:  # tu: frames spread over the episode, first and last included
            out["frames"] = ep.image_tokens[tu_frame_steps(steps, self.tu_frames)]
        return out

    def sample(self, objective: str, rng: np.random.Generator) -> dict[str, np.ndarray]:
        return self.example(objective, *self.draw(objective, rng))


def tu_frame_steps(steps: int, frames: int) -> np.ndarray:
    """int[frames]: Task Understanding's frame indices over an episode of `steps` transitions (first and last)."""
    return np.linspace(0, steps, frames).round().astype(int)


def compute_action_stats(episodes: Sequence[Episode], *, gripper_dims=(6,)) -> dict[str, ActionStats]:
    """Per-source q01/q99 statistics (SPEC §3)."""
    by_source: dict[str, list[np.ndarray]] = {}
    for ep in episodes:
        by_source.setdefault(ep.source, []).append(ep.actions)
    return {s: ActionStats.from_data(np.concatenate(a), gripper_dims=gripper_dims)
            for s, a in by_source.items()}
