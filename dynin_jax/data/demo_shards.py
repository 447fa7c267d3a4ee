"""Expert demos on disk: written as the data pipeline's MCAP shards, read back.

A demo record is one expert episode: T actions and T+1 observations (both cameras, proprio); the env side's
`envs.mjx_libero.collect.Demo` (data/ knows no env, so any object with its fields and `source` /
`standard_actions()` will do). Demos are written as the pipeline's MCAP shards
(`dynin_jax.data.mcap_shards.ShardWriter`, format dynin-mcap-v1: roles 'primary' = agentview, 'wrist' =
eye-in-hand, PNG frames, 7-D actions in the common interface (gripper absolute in [0, 1], 1 = open) as the record
gives them, 8-D LIBERO proprio). The observation after the last action is stored as a final step with a no-op
action (RLDS pairing: step t = observation t + action t), so `StandardEpisode.to_episode()` gives back exactly the
T+1 frames and T actions. One shard per task (`<out_dir>/<suite>/<task name>.mcap`), with each demo's success,
init_id, index and seed in its metadata. format='npz' writes one .npz per demo instead (the record's fields as
they are).
"""

from __future__ import annotations

import json
import os

import numpy as np

from dynin_jax.data import mcap_shards
from dynin_jax.data.images import decode_image as _decode
from dynin_jax.data.images import encode_png as _png
from dynin_jax.data.transforms import StandardEpisode
from dynin_jax.io.files import atomic_path

ROLES = ("primary", "wrist")
CAMERA_OF_ROLE = {"primary": "agentview", "wrist": "robot0_eye_in_hand"}
FORMATS = ("mcap", "npz")


class DemoWriter:
    """writer = DemoWriter(out_dir, suite); writer.add(demo); paths = writer.close().

    One shard per task (`<out_dir>/<suite>/<task name>.mcap`), flushed per episode.
    """

    def __init__(self, out_dir: str, suite: str, *, hz: float = 20.0, format: str | None = None):
        self.out_dir, self.suite, self.hz = out_dir, suite, hz
        self.format = format or "mcap"
        if self.format not in FORMATS:
            raise ValueError(f"format must be 'mcap' or 'npz', got {format!r}")
        self._writers: dict = {}
        self._meta: dict = {}
        self.paths: list[str] = []
        os.makedirs(os.path.join(out_dir, suite), exist_ok=True)

    def add(self, demo) -> str:
        if self.format == "npz":
            return self._add_npz(demo)
        w = self._writers.get(demo.task)
        if w is None:
            path = os.path.join(self.out_dir, self.suite, f"{demo.task}.mcap")
            w = mcap_shards.ShardWriter(path, source=demo.source, hz=self.hz, roles=ROLES)
            self._writers[demo.task] = w
            self._meta[demo.task] = {"success": [], "init_id": [], "index": [], "seed": []}
        name = f"init{demo.init_id}" if demo.init_id >= 0 else f"demo{demo.index}"
        ep = StandardEpisode(
            source=demo.source, episode_id=f"{demo.task}/{name}", instruction=demo.instruction,
            actions=demo.standard_actions(),
            frames={"primary": [_png(f) for f in demo.agentview], "wrist": [_png(f) for f in demo.wrist]},
            formats={"primary": "png", "wrist": "png"}, proprio=demo.state.astype(np.float32))
        w.add(ep)
        for k, v in (("success", bool(demo.success)), ("init_id", int(demo.init_id)), ("index", int(demo.index)),
                     ("seed", int(demo.seed))):
            self._meta[demo.task][k].append(v)
        return w.path

    def _add_npz(self, demo) -> str:
        path = os.path.join(self.out_dir, self.suite, f"{demo.task}__init{demo.init_id:03d}.npz")
        with atomic_path(path, suffix=".npz") as tmp:  # np.savez names its file *.npz
            np.savez_compressed(tmp, agentview=demo.agentview, wrist=demo.wrist, actions=demo.actions,
                                state=demo.state, joint_pos=demo.joint_pos,
                                meta=json.dumps({"suite": demo.suite, "task": demo.task,
                                                 "instruction": demo.instruction, "init_id": demo.init_id,
                                                 "success": bool(demo.success), "index": demo.index,
                                                 "seed": demo.seed}))
        self.paths.append(path)
        return path

    def close(self) -> list[str]:
        for task, w in self._writers.items():
            w.extra.update({"suite": self.suite, "task": task, "env": "mjx_libero", **self._meta[task]})
            self.paths.append(w.close())
        self._writers = {}
        return sorted(set(self.paths))

    def abort(self):
        for w in self._writers.values():
            w.abort()
        self._writers = {}

    def __enter__(self):
        return self

    def __exit__(self, exc_type, *_):
        if exc_type is None:
            self.close()
        else:
            self.abort()


def _stored_demos(path: str) -> list[tuple[dict, np.ndarray, bool]]:
    """[(fields but actions, actions, standard)] of the demos in one shard (.mcap) or one .npz file; `standard`: the
    actions are the common interface (float[T+1, 7], a shard's) rather than the record's own (float[T, 7], an .npz's).
    joint_pos is not stored in shards: zeros."""
    if path.endswith(".npz"):
        with np.load(path) as z:
            meta = json.loads(str(z["meta"]))
            fields = dict(suite=meta["suite"], task=meta["task"], instruction=meta["instruction"],
                          init_id=meta["init_id"], success=meta["success"], agentview=z["agentview"],
                          wrist=z["wrist"], state=z["state"], joint_pos=z["joint_pos"],
                          index=meta.get("index", -1), seed=meta.get("seed", -1))
            return [(fields, z["actions"], False)]
    out = []
    with mcap_shards.ShardReader(path) as r:
        success = json.loads(r.meta.get("success", "[]"))
        init_ids = json.loads(r.meta.get("init_id", "[]"))
        index, seeds = json.loads(r.meta.get("index", "[]")), json.loads(r.meta.get("seed", "[]"))
        suite, task = r.meta.get("suite", ""), r.meta.get("task", "")
        for e in range(len(r.episodes)):
            ep = r.read_episode(e)
            prim = np.stack([_decode(b) for b in ep.frames["primary"]])
            wrist = np.stack([_decode(b) for b in ep.frames["wrist"]])
            fields = dict(suite=suite, task=task, instruction=ep.instruction,
                          init_id=int(init_ids[e]) if e < len(init_ids) else -1,
                          success=bool(success[e]) if e < len(success) else False, agentview=prim, wrist=wrist,
                          state=ep.proprio, joint_pos=np.zeros((len(prim), 7), np.float32),
                          index=int(index[e]) if e < len(index) else -1, seed=int(seeds[e]) if e < len(seeds) else -1)
            out.append((fields, ep.actions, True))
    return out


def read_demos(path: str, record) -> list:
    """Demos back from one shard (.mcap) or one .npz file as `record` objects (the Demo class of the env that wrote
    them): `record.from_standard_actions(actions, **fields)` from a shard, `record(actions=..., **fields)` from an
    .npz."""
    return [record.from_standard_actions(a, **f) if standard else record(actions=a, **f)
            for f, a, standard in _stored_demos(path)]


def read_demo_frames(path: str) -> list[tuple[np.ndarray, np.ndarray]]:
    """[(agentview uint8[T+1, H, W, 3], wrist uint8[T+1, H, W, 3])] per demo of one shard (.mcap) or .npz file."""
    return [(f["agentview"], f["wrist"]) for f, _, _ in _stored_demos(path)]
