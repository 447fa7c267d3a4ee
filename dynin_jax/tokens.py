"""The shared token space (SPEC §2): one frozen object derives every id range from block sizes.

Layout (default, Dynin-Omni compatible, total 139520):

    text + control (LLaDA)   0      .. 126463   126464
    vision (MAGViT-v2 LFQ)   126464 .. 134655     8192
    speech (EMOVA, inactive) 134656 .. 138751     4096
    action (B_A <= 256)      138752 .. 139007      256
    sensor blocks (2 x 256)  139008 .. 139519      512

`TokenSpace.compact()` (9344 ids: bytes + specials, 8192 image codes, actions, sensors) serves runs from
scratch, `tiny()` the CPU tests. Special and robot control ids live inside the text block (LLaDA reserved
slots in the default space). Nothing else in
the package hard-codes an id: everything asks a `TokenSpace`.
"""

from __future__ import annotations

import dataclasses
import enum
import json
from typing import Any

CONTROL_NAMES = ("po", "wm", "tu", "gp", "soact", "eoact", "sosen", "eosen", "meta")
SPACE_NAMES = ("dynin_omni", "tiny", "compact")  # TokenSpace.by_name
OBJECTIVE_CONTROL = {"po": "po", "wm": "wm", "tu": "tu", "gp": "gp"}


class Modality(enum.IntEnum):
    """Per-position modality ids. Sensor type m has id SENSOR + m."""

    TEXT = 0
    VISION = 1
    SPEECH = 2
    ACTION = 3
    SENSOR = 4  # sensor type m -> 4 + m


@dataclasses.dataclass(frozen=True)
class TokenSpace:
    """Vocabulary blocks laid out contiguously in the order text, vision, speech, action, sensors.

    Attributes:
      text_size: size of the text + control block (starts at id 0).
      vision_size: number of image codes.
      speech_size: number of speech codes (inherited, inactive; may be 0).
      action_size: reserved action block; stage-specific B_A bins use its first B_A ids.
      sensor_block_sizes: one reserved block per sensor type (may be empty).
      mask_id, bos_id, eos_id, pad_id, soi_id, eoi_id: special ids inside the text block.
      control_start: first id of the robot control tokens (CONTROL_NAMES in order), inside the text block.
    """

    text_size: int
    vision_size: int
    speech_size: int
    action_size: int
    sensor_block_sizes: tuple[int, ...]
    mask_id: int
    bos_id: int
    eos_id: int
    pad_id: int
    soi_id: int
    eoi_id: int
    control_start: int
    name: str = "custom"

    def __post_init__(self):
        object.__setattr__(self, "sensor_block_sizes", tuple(int(s) for s in self.sensor_block_sizes))
        for field in ("text_size", "vision_size", "action_size"):
            if int(getattr(self, field)) <= 0:
                raise ValueError(f"TokenSpace.{field}={getattr(self, field)} must be > 0")
        if self.speech_size < 0:
            raise ValueError(f"TokenSpace.speech_size={self.speech_size} must be >= 0")
        for m, s in enumerate(self.sensor_block_sizes):
            if s <= 0:
                raise ValueError(f"TokenSpace.sensor_block_sizes[{m}]={s} must be > 0")
        named = {f: getattr(self, f) for f in ("mask_id", "bos_id", "eos_id", "soi_id", "eoi_id")}
        named.update({f"<|{n}|>": self.control_start + i for i, n in enumerate(CONTROL_NAMES)})
        for label, i in list(named.items()) + [("pad_id", self.pad_id)]:
            if not 0 <= i < self.text_size:
                raise ValueError(
                    f"TokenSpace {label}={i} must lie inside the text block [0, {self.text_size})")
        seen: dict[int, str] = {}
        for label, i in named.items():  # pad may equal eos (LLaDA pads with EOS)
            if i in seen:
                raise ValueError(f"TokenSpace ids overlap: {label} and {seen[i]} are both {i}")
            seen[i] = label
        if self.pad_id in seen and seen[self.pad_id] != "eos_id":
            raise ValueError(f"TokenSpace pad_id={self.pad_id} overlaps {seen[self.pad_id]}")

    # ---- constructors -------------------------------------------------------------------------
    @classmethod
    def dynin_omni(cls, *, action_size: int = 256, sensor_block_sizes=(256, 256),
                   control_start: int = 126110) -> "TokenSpace":
        """The 8B layout of SPEC §2 (Dynin-Omni vocab 138752 plus action and sensor rows)."""
        return cls(text_size=126464, vision_size=8192, speech_size=4096, action_size=action_size,
                   sensor_block_sizes=tuple(sensor_block_sizes), mask_id=126336, bos_id=126080,
                   eos_id=126081, pad_id=126081, soi_id=126084, eoi_id=126085,
                   control_start=control_start, name="dynin_omni")

    @classmethod
    def tiny(cls, *, vision_size: int = 256, action_size: int = 64,
             sensor_block_sizes=(32, 32)) -> "TokenSpace":
        """Same structure with small blocks: byte-level text (ids 0..255 are bytes)."""
        return cls(text_size=384, vision_size=vision_size, speech_size=32, action_size=action_size,
                   sensor_block_sizes=tuple(sensor_block_sizes), mask_id=260, bos_id=256, eos_id=257,
                   pad_id=257, soi_id=258, eoi_id=259, control_start=264, name="tiny")

    @classmethod
    def compact(cls, *, vision_size: int = 8192, action_size: int = 256,
                sensor_block_sizes=(256, 256)) -> "TokenSpace":
        """For runs that start from scratch (the LIBERO recipe): byte-level text with the tiny space's
        specials, a full 13-bit LFQ codebook, no speech block. 9344 ids instead of 139520, so a `small`
        model's embedding and head shrink from 214M to 14M parameters. Upstream (Dynin-Omni / LLaDA)
        weights need `dynin_omni`."""
        return cls(text_size=384, vision_size=vision_size, speech_size=0, action_size=action_size,
                   sensor_block_sizes=tuple(sensor_block_sizes), mask_id=260, bos_id=256, eos_id=257,
                   pad_id=257, soi_id=258, eoi_id=259, control_start=264, name="compact")

    @classmethod
    def by_name(cls, name: str, **kw) -> "TokenSpace":
        """One of SPACE_NAMES."""
        makers = {"dynin_omni": cls.dynin_omni, "tiny": cls.tiny, "compact": cls.compact}
        if name not in makers:
            raise ValueError(f"unknown token space {name!r}; expected one of {sorted(makers)}")
        return makers[name](**kw)

    # ---- block offsets ------------------------------------------------------------------------
    @property
    def vision_start(self) -> int:
        return self.text_size

    @property
    def speech_start(self) -> int:
        return self.vision_start + self.vision_size

    @property
    def action_start(self) -> int:
        return self.speech_start + self.speech_size

    @property
    def sensor_starts(self) -> tuple[int, ...]:
        starts, s = [], self.action_start + self.action_size
        for size in self.sensor_block_sizes:
            starts.append(s)
            s += size
        return tuple(starts)

    @property
    def total(self) -> int:
        return self.action_start + self.action_size + sum(self.sensor_block_sizes)

    vocab_size = total

    @property
    def num_sensor_types(self) -> int:
        return len(self.sensor_block_sizes)

    def range(self, modality: int) -> tuple[int, int]:
        """[start, stop) of a modality's block. `Modality.SENSOR + m` gives sensor type m."""
        modality = int(modality)
        if modality == Modality.TEXT:
            return 0, self.text_size
        if modality == Modality.VISION:
            return self.vision_start, self.speech_start
        if modality == Modality.SPEECH:
            return self.speech_start, self.action_start
        if modality == Modality.ACTION:
            return self.action_start, self.action_start + self.action_size
        m = modality - Modality.SENSOR
        if 0 <= m < self.num_sensor_types:
            return self.sensor_starts[m], self.sensor_starts[m] + self.sensor_block_sizes[m]
        raise ValueError(f"unknown modality id {modality}; this space has {self.num_sensor_types} "
                         "sensor types")

    def slice(self, modality: int) -> slice:
        return slice(*self.range(modality))

    def action_range(self, num_bins: int) -> tuple[int, int]:
        """Ids of the first `num_bins` action bins (the active B_A of a stage)."""
        if not 1 <= num_bins <= self.action_size:
            raise ValueError(f"num_bins={num_bins} must be in [1, action_size={self.action_size}]")
        return self.action_start, self.action_start + num_bins

    def modality_of(self, token_id: int) -> int:
        """Modality id of one global token id."""
        if not 0 <= token_id < self.total:
            raise ValueError(f"token id {token_id} outside the token space [0, {self.total})")
        for mod in [Modality.TEXT, Modality.VISION, Modality.SPEECH, Modality.ACTION] + [
                Modality.SENSOR + m for m in range(self.num_sensor_types)]:
            lo, hi = self.range(mod)
            if lo <= token_id < hi:
                return int(mod)
        raise AssertionError("unreachable: blocks cover [0, total)")

    # ---- control tokens -----------------------------------------------------------------------
    def control_id(self, name: str) -> int:
        """Id of a robot control token (`po`, `wm`, `tu`, `gp`, `soact`, ...)."""
        if name not in CONTROL_NAMES:
            raise ValueError(f"unknown control token {name!r}; expected one of {CONTROL_NAMES}")
        return self.control_start + CONTROL_NAMES.index(name)

    @property
    def control_ids(self) -> dict[str, int]:
        return {n: self.control_id(n) for n in CONTROL_NAMES}

    @property
    def special_ids(self) -> dict[str, int]:
        return {"mask": self.mask_id, "bos": self.bos_id, "eos": self.eos_id, "pad": self.pad_id,
                "soi": self.soi_id, "eoi": self.eoi_id}

    # ---- serialization ------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["sensor_block_sizes"] = list(self.sensor_block_sizes)
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "TokenSpace":
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - fields)
        missing = sorted(f for f in fields - set(d) if f != "name")
        if unknown or missing:
            raise ValueError(f"TokenSpace dict: unknown keys {unknown}, missing keys {missing}")
        return cls(**{k: (tuple(v) if k == "sensor_block_sizes" else v) for k, v in d.items()})

    @classmethod
    def from_json(cls, text: str) -> "TokenSpace":
        return cls.from_dict(json.loads(text))
