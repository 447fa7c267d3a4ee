"""Per-source standardization of RLDS episodes to the common 7-D end-effector interface.

    action = [3 translation, 3 rotation, gripper]   gripper absolute in [0, 1], 1 = open

Each source is one declarative entry of `data/oxe_registry.json` (reference oxe_data.md §2.4):

    cameras    {"primary": step key | null, "secondary": ..., "wrist": ...}
    language   {"key": step key, "encoding": "text" | "codepoints"}
    action     motion parts, concatenated to 6 dims, each one of
                 {"key": K}                               the whole leaf (flattened per step)
                 {"key": K, "slice": [a, b]}              a slice of it
                 {"key": K, "slice": [a, b], "rotation": "quat_xyzw->euler_xyz"}   converted
                 {"zeros": n}                             unused dims (0 before tokenization)
    gripper    {"key": K, "index": i, "ops": [...]} with ops applied left to right from
               GRIPPER_OPS (r2a, bin, inv, clip, float), or {"const": 0 | 1} (ZERO / ONE)
    relabel    null | "state_delta" (bridge: motion = state[t+1, :6] - state[t, :6], last step dropped)
    filters    from FILTERS: "drop_first" (bridge: the first step goes, whatever its action, as openvla's
               bridge_oxe/bridge_orig_dataset_transform), "zero_action_after_norm" (droid; the pipeline)

`standardize(raw, spec)` turns a `rlds.RawEpisode` into a `StandardEpisode`; the primitive functions
(`rel2abs_gripper`, `binarize_gripper`, rotation conversions) are pure numpy/scipy and tested alone.
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Any, Callable, Mapping

import numpy as np
from scipy.spatial.transform import Rotation

from dynin_jax.data.episodes import Episode
from dynin_jax.data.rlds import RawEpisode, decode_codepoints, sniff_image_format
from dynin_jax.io.names import closest_name

REGISTRY_PATH = os.path.join(os.path.dirname(__file__), "..", "..", "data", "oxe_registry.json")
CAMERA_ROLES = ("primary", "secondary", "wrist")
ACTION_SPACES = ("eef", "joint_pos", "base_2d")
FILTERS = ("drop_first", "zero_action_after_norm")


class TransformError(ValueError):
    """A registry entry or episode that cannot be standardized."""


# ---- gripper primitives (reference §2.2) --------------------------------------------------------
def rel2abs_gripper(g: np.ndarray) -> np.ndarray:
    """Relative (+1 close, -1 open, 0 hold; thresholds +-0.1) -> absolute (1 open, 0 closed).

    Each step holds the last nonzero command; before the first command the gripper is in the state
    opposite to it; with no command at all the whole trajectory is open.  g: float[T] -> float32[T]."""
    g = np.asarray(g, np.float64).reshape(-1)
    cmd = np.where(g < -0.1, 1, np.where(g > 0.1, -1, 0))  # +1 open, -1 closed
    nz = np.flatnonzero(cmd)
    state = -cmd[nz[0]] if nz.size else 1
    out = np.empty(g.shape, np.float32)
    for t, c in enumerate(cmd):
        if c != 0:
            state = c
        out[t] = state / 2 + 0.5
    return out


def binarize_gripper(g: np.ndarray, open_above: float = 0.95, closed_below: float = 0.05) -> np.ndarray:
    """Continuous -> {0, 1}: > 0.95 open, < 0.05 closed; an in-between value takes the state reached
    after it (backward scan); a trailing in-between run takes the last value rounded.  float[T] -> float32[T]."""
    g = np.asarray(g, np.float64).reshape(-1)
    out = np.empty(g.shape, np.float32)
    nxt = None
    for t in range(g.size - 1, -1, -1):
        if g[t] > open_above:
            nxt = 1.0
        elif g[t] < closed_below:
            nxt = 0.0
        out[t] = nxt if nxt is not None else float(g[-1] > 0.5)
    return out


GRIPPER_OPS: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "r2a": rel2abs_gripper,
    "bin": binarize_gripper,
    "inv": lambda g: 1.0 - np.asarray(g, np.float64),
    "clip": lambda g: np.clip(np.asarray(g, np.float64), 0.0, 1.0),
    "float": lambda g: np.asarray(g, np.float64),
}


# ---- rotation conversions (scipy; 'xyz' = extrinsic, R = Rz Ry Rx as tensorflow_graphics) --------
def quat_xyzw_to_euler(q: np.ndarray) -> np.ndarray:
    """float[..., 4] quaternions [x, y, z, w] -> float[..., 3] (roll, pitch, yaw), R = Rz Ry Rx."""
    q = np.asarray(q, np.float64)
    norms = np.linalg.norm(q, axis=-1)
    if (norms < 1e-12).any():
        raise TransformError(f"zero-norm quaternion at index {np.argwhere(norms < 1e-12)[0].tolist()}")
    return Rotation.from_quat(q.reshape(-1, 4)).as_euler("xyz").reshape(q.shape[:-1] + (3,))


def euler_to_quat_xyzw(e: np.ndarray) -> np.ndarray:
    e = np.asarray(e, np.float64)
    return Rotation.from_euler("xyz", e.reshape(-1, 3)).as_quat().reshape(e.shape[:-1] + (4,))


def axis_angle_to_euler(v: np.ndarray) -> np.ndarray:
    """float[..., 3] rotation vectors (axis * angle) -> float[..., 3] euler xyz."""
    v = np.asarray(v, np.float64)
    return Rotation.from_rotvec(v.reshape(-1, 3)).as_euler("xyz").reshape(v.shape)


def euler_to_axis_angle(e: np.ndarray) -> np.ndarray:
    e = np.asarray(e, np.float64)
    return Rotation.from_euler("xyz", e.reshape(-1, 3)).as_rotvec().reshape(e.shape)


ROTATIONS: dict[str, tuple[int, Callable[[np.ndarray], np.ndarray]]] = {
    "quat_xyzw->euler_xyz": (4, quat_xyzw_to_euler),
    "axis_angle->euler_xyz": (3, axis_angle_to_euler),
    "euler_xyz->axis_angle": (3, euler_to_axis_angle),
}


# ---- registry ------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class SourceSpec:
    """One OXE source: where its cameras, language and action live, and how they become 7-D."""

    name: str
    cameras: Mapping[str, str | None]
    language: Mapping[str, str]
    action: tuple[Mapping[str, Any], ...]
    gripper: Mapping[str, Any]
    action_space: str = "eef"
    relabel: str | None = None
    filters: tuple[str, ...] = ()
    channel_order: str = "rgb"
    proprio: str | None = None
    hz: float | None = None
    train_episodes: int | None = None
    version: str | None = None
    notes: str = ""

    def __post_init__(self):
        where = f"registry source {self.name!r}"
        bad = sorted(set(self.cameras) - set(CAMERA_ROLES))
        if bad:
            raise TransformError(f"{where}: unknown camera roles {bad}; expected {CAMERA_ROLES}")
        if not any(self.cameras.get(r) for r in CAMERA_ROLES):
            raise TransformError(f"{where}: no camera key")
        if self.action_space not in ACTION_SPACES:
            raise TransformError(f"{where}: action_space={self.action_space!r}; expected {ACTION_SPACES}")
        if self.channel_order not in ("rgb", "bgr"):
            raise TransformError(f"{where}: channel_order={self.channel_order!r}; expected 'rgb' or 'bgr'")
        if self.language.get("encoding", "text") not in ("text", "codepoints"):
            raise TransformError(f"{where}: language.encoding must be 'text' or 'codepoints'")
        if self.relabel not in (None, "state_delta"):
            raise TransformError(f"{where}: relabel={self.relabel!r}; expected null or 'state_delta'")
        for f in self.filters:
            if f not in FILTERS:
                close = closest_name(f, FILTERS, cutoff=0.6)
                raise TransformError(f"{where}: unknown filter {f!r}; expected one of {FILTERS}"
                                     + (f" (did you mean {close!r}?)" if close else ""))
        if self.action_space == "eef":
            width = 0
            for part in self.action:
                width += _part_width(part, where)
            if width != 6:
                raise TransformError(f"{where}: action parts give {width} motion dims, expected 6")
            if "const" not in self.gripper:
                for op in self.gripper.get("ops", []):
                    if op not in GRIPPER_OPS:
                        raise TransformError(f"{where}: unknown gripper op {op!r}; expected one of "
                                             f"{sorted(GRIPPER_OPS)}")
                if "key" not in self.gripper:
                    raise TransformError(f"{where}: gripper needs 'key' (with 'index', 'ops') or 'const'")

    @property
    def trainable(self) -> bool:
        """Only end-effector sources map to the 7-D interface (joint-position sources are registered
        for completeness; openvla rejects them too)."""
        return self.action_space == "eef"

    def camera_key(self, role: str) -> str | None:
        return self.cameras.get(role)

    def needed_keys(self) -> list[str]:
        """Flat `steps/...` keys that standardization reads (the reader decodes only these)."""
        keys = {f"steps/{k}" for k in self.cameras.values() if k}
        keys.add(f"steps/{self.language['key']}")
        for part in self.action:
            if "key" in part:
                keys.add(f"steps/{part['key']}")
        if "key" in self.gripper:
            keys.add(f"steps/{self.gripper['key']}")
        if self.relabel == "state_delta" or self.proprio:
            keys.add(f"steps/{self.proprio or 'observation/state'}")
        keys.update(("steps/is_first", "steps/is_last", "steps/is_terminal"))
        return sorted(keys)

    @classmethod
    def from_dict(cls, name: str, d: Mapping[str, Any]) -> "SourceSpec":
        fields = {f.name for f in dataclasses.fields(cls)} - {"name"}
        unknown = sorted(set(d) - fields)
        if unknown:
            raise TransformError(f"registry source {name!r}: unknown fields {unknown}")
        kw = dict(d)
        kw["action"] = tuple(kw.get("action", ()))
        kw["filters"] = tuple(kw.get("filters", ()))
        return cls(name=name, **kw)


def _part_width(part: Mapping[str, Any], where: str) -> int:
    if "zeros" in part:
        return int(part["zeros"])
    if "key" not in part:
        raise TransformError(f"{where}: action part {dict(part)} needs 'key' or 'zeros'")
    if "rotation" in part:
        if part["rotation"] not in ROTATIONS:
            raise TransformError(f"{where}: unknown rotation {part['rotation']!r}; expected {sorted(ROTATIONS)}")
        return 3
    if "slice" in part:
        a, b = part["slice"]
        return b - a
    if "width" in part:
        return int(part["width"])
    raise TransformError(f"{where}: action part {dict(part)} needs 'slice' or 'width' (its size)")


def load_registry(path: str = REGISTRY_PATH) -> dict[str, SourceSpec]:
    with open(path) as f:
        doc = json.load(f)
    sources = doc.get("sources")
    if not isinstance(sources, dict) or not sources:
        raise TransformError(f"{path}: expected {{'sources': {{name: entry}}}}")
    return {name: SourceSpec.from_dict(name, entry) for name, entry in sources.items()}


# ---- standardization -----------------------------------------------------------------------------
@dataclasses.dataclass
class StandardEpisode:
    """One episode in the 7-D interface; frames stay encoded (bytes, as in the source).

    actions: float32[T, 7]; frames: {role: list of T encoded images}; proprio: float32[T, p] or None.
    RLDS steps pair observation t with action t; the last step's action has no successor frame
    (`to_episode` drops it, giving the T frames / T - 1 actions of an `Episode`).
    """

    source: str
    episode_id: str
    instruction: str
    actions: np.ndarray
    frames: dict[str, list[bytes]]
    formats: dict[str, str]
    proprio: np.ndarray | None = None
    channel_order: str = "rgb"
    gripper_clipped: int = 0  # gripper values outside [0, 1] before the final clip

    @property
    def num_steps(self) -> int:
        return int(self.actions.shape[0])

    def to_episode(self, decode: Callable[[bytes], np.ndarray], role: str = "primary") -> Episode:
        images = np.stack([decode(b) for b in self.frames[role]])
        if self.channel_order == "bgr":
            images = images[..., ::-1]
        return Episode(images=np.ascontiguousarray(images), actions=self.actions[:-1],
                       instruction=self.instruction, source=self.source)


def _leaf(raw: RawEpisode, key: str, where: str) -> np.ndarray:
    if key not in raw.steps:
        raise TransformError(f"{where}: step key {key!r} not in episode (has {sorted(raw.steps)})")
    v = raw.steps[key]
    if isinstance(v, list):
        raise TransformError(f"{where}: step key {key!r} holds images/text, expected a tensor")
    return np.asarray(v).reshape(raw.num_steps, -1).astype(np.float64)


def _instruction(raw: RawEpisode, spec: SourceSpec, where: str) -> str:
    key = spec.language["key"]
    if key not in raw.steps:
        raise TransformError(f"{where}: language key {key!r} not in episode")
    v = raw.steps[key]
    if spec.language.get("encoding", "text") == "codepoints":
        arr = np.asarray(v)
        texts = [decode_codepoints(arr[t]) for t in range(min(arr.shape[0], 1))]
    else:
        texts = [s for s in v if s.strip()][:1]
    return texts[0].strip() if texts else ""


def standardize(raw: RawEpisode, spec: SourceSpec) -> StandardEpisode:
    """RawEpisode -> StandardEpisode for one registry entry."""
    where = f"{spec.name} episode {raw.episode_id}"
    if not spec.trainable:
        raise TransformError(f"{where}: action_space={spec.action_space!r} has no 7-D end-effector "
                             "mapping")
    T = raw.num_steps
    parts = []
    for part in spec.action:
        if "zeros" in part:
            parts.append(np.zeros((T, int(part["zeros"]))))
            continue
        x = _leaf(raw, part["key"], where)
        if "slice" in part:
            a, b = part["slice"]
            x = x[:, a:b]
        if "rotation" in part:
            width, fn = ROTATIONS[part["rotation"]]
            if x.shape[1] != width:
                raise TransformError(f"{where}: rotation {part['rotation']} needs {width} values, got "
                                     f"{x.shape[1]} from {part['key']}")
            x = fn(x)
        if "width" in part and x.shape[1] != int(part["width"]):
            raise TransformError(f"{where}: {part['key']} has {x.shape[1]} dims, registry says "
                                 f"{part['width']}")
        parts.append(x)
    motion = np.concatenate(parts, axis=1) if parts else np.zeros((T, 6))
    g_spec = spec.gripper
    if "const" in g_spec:
        grip = np.full(T, float(g_spec["const"]))
    else:
        g = _leaf(raw, g_spec["key"], where)
        grip = g[:, int(g_spec.get("index", 0))]
        for op in g_spec.get("ops", []):
            grip = GRIPPER_OPS[op](grip)
    grip = np.asarray(grip, np.float64)
    clipped = int(((grip < -1e-6) | (grip > 1 + 1e-6)).sum())
    actions = np.concatenate([motion, np.clip(grip, 0.0, 1.0)[:, None]], axis=1)
    frames = {r: list(raw.steps[f"{k}"]) if k in raw.steps else None
              for r, k in spec.cameras.items() if k}
    missing = [spec.cameras[r] for r, v in frames.items() if v is None]
    if missing:
        raise TransformError(f"{where}: camera keys {missing} not in episode")
    proprio = _leaf(raw, spec.proprio, where).astype(np.float32) if spec.proprio else None
    keep = np.arange(T)
    if "drop_first" in spec.filters and T:
        # openvla drops Bridge's first step unconditionally: its "zero" action is ~1e-7, not exactly 0
        keep = keep[1:]
    if spec.relabel == "state_delta":
        state = _leaf(raw, spec.proprio or "observation/state", where)[keep]
        actions = actions[keep]
        actions[:-1, :6] = state[1:, :6] - state[:-1, :6]
        keep, actions = keep[:-1], actions[:-1]  # the last step has no successor state
    else:
        actions = actions[keep]
    frames = {r: [v[i] for i in keep] for r, v in frames.items()}
    if proprio is not None:
        proprio = proprio[keep]
    formats = {r: sniff_image_format(v[0]) for r, v in frames.items() if v}
    if not np.all(np.isfinite(actions)):
        bad = np.argwhere(~np.isfinite(actions))[0].tolist()
        raise TransformError(f"{where}: non-finite action at [step, dim]={bad}")
    return StandardEpisode(spec.name, raw.episode_id, _instruction(raw, spec, where),
                           actions.astype(np.float32), frames, formats, proprio, spec.channel_order, clipped)
