"""Per-source action statistics of the standardized actions (paper §4.1, reference oxe_data.md §3).

q01/q99 are exact (`numpy.quantile`, linear interpolation) over every training transition of the
source (an episode's T steps give T - 1 transitions: the last step's action has no successor frame).
The gripper is absolute and excluded (bounds forced to (0, 1)); motion dims whose max - min <= tol are
flagged constant and become `zero_dims` (set to 0 before tokenization). Stored as `stats.json` next to
the shards of a source; `ActionStats` (tokenizers/action.py) is what training and checkpoints use.
"""

from __future__ import annotations

import json
import os
from typing import Sequence

import numpy as np

from dynin_jax.data.mcap_shards import ShardReader, list_shards
from dynin_jax.io.files import atomic_json
from dynin_jax.tokenizers.action import ActionStats

STATS_FILE = "stats.json"
METHOD = "exact: numpy.quantile (linear) over all transitions, after standardization"


def transitions(actions: np.ndarray) -> np.ndarray:
    """Per-step actions float[T, 7] of one episode -> its training transitions float[T - 1, 7]."""
    return actions[:-1]


def source_stats(episode_actions: Sequence[np.ndarray], *, source: str, gripper_dims=(6,),
                 const_tol: float = 1e-8) -> dict:
    """Statistics of one source from its episodes' per-step actions (each float[T, 7])."""
    parts = [transitions(np.asarray(a, np.float32)) for a in episode_actions]
    parts = [p for p in parts if len(p)]
    if not parts:
        raise ValueError(f"source {source!r}: no transitions to compute statistics from")
    a = np.concatenate(parts).astype(np.float64)
    st = ActionStats.from_data(a, gripper_dims=gripper_dims, const_tol=const_tol)
    return {"source": source, "method": METHOD, "num_transitions": int(a.shape[0]),
            "num_trajectories": len(parts), "q01": np.quantile(a, 0.01, axis=0).tolist(),
            "q99": np.quantile(a, 0.99, axis=0).tolist(), "mean": a.mean(0).tolist(), "std": a.std(0).tolist(),
            "min": a.min(0).tolist(), "max": a.max(0).tolist(), "constant_dims": list(st.zero_dims),
            "gripper_dims": list(st.gripper_dims), "action_stats": st.to_dict()}


def compute_shard_dir_stats(directory: str, source: str | None = None) -> dict:
    """Statistics over every shard in `directory` (reads only the low-dim attachments)."""
    episodes, name = [], source
    for path in list_shards(directory):
        with ShardReader(path) as sh:
            name = name or sh.source
            low = sh.lowdim()
            s = low["episode_starts"]
            episodes += [low["actions"][s[i]:s[i + 1]] for i in range(len(s) - 1)]
    if name is None:
        raise ValueError(f"{directory} holds no .mcap shards")
    return source_stats(episodes, source=name)


def write_stats(directory: str, stats: dict) -> str:
    return atomic_json(os.path.join(directory, STATS_FILE), stats, indent=1)


def load_stats(directory: str) -> ActionStats:
    path = os.path.join(directory, STATS_FILE)
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path} is missing: run `python -m dynin_jax.data.convert` (it writes the "
                                "statistics) or dynin_jax.data.stats.compute_shard_dir_stats")
    with open(path) as f:
        return ActionStats.from_dict(json.load(f)["action_stats"])
