"""Demo records and their on-disk form.

A `Demo` is one expert episode: T actions and T+1 observations (both cameras, proprio). Demos are
written as the data pipeline's MCAP shards (`dynin_jax.data.mcap_shards.ShardWriter`, format
dynin-mcap-v1: roles 'primary' = agentview, 'wrist' = eye-in-hand, PNG frames, 7-D actions with the
gripper as absolute [0, 1] (1 = open), 8-D LIBERO proprio). The observation after the last action is
stored as a final step with a no-op action (RLDS pairing: step t = observation t + action t), so
`StandardEpisode.to_episode()` gives back exactly the T+1 frames and T actions.
Without the data package (envs/ must stay importable alone) it falls back to one .npz per demo.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os

import numpy as np

from .controller import env_actions_from_standard, standard_from_env_actions

ROLES = ("primary", "wrist")
CAMERA_OF_ROLE = {"primary": "agentview", "wrist": "robot0_eye_in_hand"}


@dataclasses.dataclass
class Demo:
    """agentview, wrist: uint8[T+1, H, W, 3]; actions: float32[T, 7] (LIBERO: gripper +1 closes);
    state: float32[T+1, 8] (eef pos, eef axis-angle, 2 finger joints); joint_pos: float32[T+1, 7].
    init_id: the stored initial state it started from (-1: a fresh layout); index: the demo's number within
    its task; seed: the layout's seed under init='random' (init_states.demo_seed; -1 for stored states)."""
    suite: str
    task: str
    instruction: str
    init_id: int
    success: bool
    agentview: np.ndarray
    wrist: np.ndarray
    actions: np.ndarray
    state: np.ndarray
    joint_pos: np.ndarray
    index: int = -1
    seed: int = -1

    def __post_init__(self):
        t = self.actions.shape[0]
        for name in ("agentview", "wrist", "state", "joint_pos"):
            v = getattr(self, name)
            if v.shape[0] != t + 1:
                raise ValueError(f"Demo.{name} has {v.shape[0]} rows for {t} actions; expected T+1 = {t + 1}")
        if self.actions.ndim != 2 or self.actions.shape[1] != 7:
            raise ValueError(f"Demo.actions must be float32[T, 7], got {self.actions.shape}")

    @property
    def source(self) -> str:
        return f"mjx_{self.suite}"

    def standard_actions(self) -> np.ndarray:
        """float32[T+1, 7]: LIBERO deltas unchanged, gripper mapped to [0, 1] (1 = open); a final no-op."""
        a = standard_from_env_actions(self.actions)
        last = np.zeros((1, 7), np.float32)
        last[0, 6] = a[-1, 6] if len(a) else 1.0
        return np.concatenate([a, last], 0)

    def to_episode(self):
        """The package's common record (agentview frames), for the sample pipeline."""
        from dynin_jax.data.episodes import Episode
        return Episode(images=self.agentview, actions=self.standard_actions()[:-1], instruction=self.instruction,
                       source=self.source)


def _png(img: np.ndarray) -> bytes:
    from PIL import Image
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def _decode(data: bytes) -> np.ndarray:
    from PIL import Image
    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


def _have_shards() -> bool:
    try:
        from dynin_jax.data import mcap_shards  # noqa: F401
        from dynin_jax.data.transforms import StandardEpisode  # noqa: F401
    except Exception:  # noqa: BLE001 - the data package is optional for envs/
        return False
    return hasattr(mcap_shards, "ShardWriter")


class DemoWriter:
    """writer = DemoWriter(out_dir, suite); writer.add(demo); paths = writer.close().

    One shard per task (`<out_dir>/<suite>/<task name>.mcap`), flushed per episode.
    """

    def __init__(self, out_dir: str, suite: str, *, hz: float = 20.0, format: str | None = None):
        self.out_dir, self.suite, self.hz = out_dir, suite, hz
        self.format = format or ("mcap" if _have_shards() else "npz")
        if self.format not in ("mcap", "npz"):
            raise ValueError(f"format must be 'mcap' or 'npz', got {format!r}")
        if self.format == "mcap" and not _have_shards():
            raise ValueError("format='mcap' needs dynin_jax.data.mcap_shards (the data package)")
        self._writers: dict = {}
        self._meta: dict = {}
        self.paths: list[str] = []
        os.makedirs(os.path.join(out_dir, suite), exist_ok=True)

    def add(self, demo: Demo) -> str:
        if self.format == "npz":
            return self._add_npz(demo)
        from dynin_jax.data import mcap_shards
        from dynin_jax.data.transforms import StandardEpisode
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

    def _add_npz(self, demo: Demo) -> str:
        path = os.path.join(self.out_dir, self.suite, f"{demo.task}__init{demo.init_id:03d}.npz")
        tmp = path + ".tmp.npz"
        np.savez_compressed(tmp, agentview=demo.agentview, wrist=demo.wrist, actions=demo.actions,
                            state=demo.state, joint_pos=demo.joint_pos,
                            meta=json.dumps({"suite": demo.suite, "task": demo.task, "instruction": demo.instruction,
                                             "init_id": demo.init_id, "success": bool(demo.success),
                                             "index": demo.index, "seed": demo.seed}))
        os.replace(tmp, path)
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


def read_demos(path: str) -> list[Demo]:
    """Demos back from one shard (.mcap) or one .npz file (joint_pos is not stored in shards: zeros)."""
    if path.endswith(".npz"):
        with np.load(path) as z:
            meta = json.loads(str(z["meta"]))
            return [Demo(meta["suite"], meta["task"], meta["instruction"], meta["init_id"], meta["success"],
                         z["agentview"], z["wrist"], z["actions"], z["state"], z["joint_pos"],
                         meta.get("index", -1), meta.get("seed", -1))]
    from dynin_jax.data import mcap_shards
    out = []
    with mcap_shards.ShardReader(path) as r:
        success = json.loads(r.meta.get("success", "[]"))
        init_ids = json.loads(r.meta.get("init_id", "[]"))
        index, seeds = json.loads(r.meta.get("index", "[]")), json.loads(r.meta.get("seed", "[]"))
        suite, task = r.meta.get("suite", ""), r.meta.get("task", "")
        for e in range(len(r.episodes)):
            ep = r.read_episode(e)
            a = env_actions_from_standard(ep.actions[:-1])
            prim = np.stack([_decode(b) for b in ep.frames["primary"]])
            wrist = np.stack([_decode(b) for b in ep.frames["wrist"]])
            out.append(Demo(suite, task, ep.instruction, int(init_ids[e]) if e < len(init_ids) else -1,
                            bool(success[e]) if e < len(success) else False, prim, wrist, a,
                            ep.proprio, np.zeros((len(prim), 7), np.float32),
                            int(index[e]) if e < len(index) else -1, int(seeds[e]) if e < len(seeds) else -1))
    return out
