"""Static sequence layouts of the four training objectives (SPEC §4, paper §3.3).

Every objective has one fixed layout per `LayoutConfig`, so each objective compiles once. The template
is `[o; x^V; x^T; x^A; x^V_{t+1}; x^V_g; x^S; x^M]` with typed delimiters, except that the Stage-2
metadata text sits right after the instruction (paper §4.3.1: "before the target action span") and the
sensor windows follow it, also before the action span: the PO goal image stays the last span, so hiding
it (goal dropout) leaves exactly the goal-free layout and one checkpoint serves both compositions:

    PO  <|po|> <|soi|> V_t <|eoi|> | BOS instr EOS pad.. | [<|meta|> metadata EOS pad..]
        | [<|sosen|> S_m <|eosen|>  per sensor type m] | <|soact|> A* <|eoact|> | [<|soi|> V_goal <|eoi|>]
    WM  <|wm|> <|soi|> V_t <|eoi|> | BOS instr EOS pad.. | <|soact|> A <|eoact|> | <|soi|> V_{t+1}* <|eoi|>
    GP  <|gp|> <|soi|> V_0 <|eoi|> | BOS instr EOS pad.. | <|soi|> V_goal* <|eoi|>
    TU  <|tu|> (<|soi|> frame_f <|eoi|>) x tu_frames | BOS (instr EOS pad..)*

`*` marks the single target span. Span names:

    objective                    the objective control token (fixed)
    image, image_soi, image_eoi  current / initial frame and its delimiters
    instruction                  BOS + text + EOS-padding, instruction_len positions (PO/WM/GP, context);
                                 in TU the BOS is the fixed span `instruction_bos` and `instruction`
                                 (instruction_len - 1 positions: text, EOS, EOS-padding) is the target
    metadata_meta, metadata      `<|meta|>` + metadata text + EOS-padding: metadata_len positions in all
    action, action_soact, action_eoact
    next_image(_soi/_eoi), goal_image(_soi/_eoi)
    frame{f}(_soi/_eoi)          TU frames, f = 0 .. tu_frames - 1
    sensor{m}(_sosen/_eosen)     one window per sensor type m

Fixed (delimiter / control) spans carry the name of their token in `Span.token` ("po", "soi", "bos",
"soact", ...: a TokenSpace control name or special name); their modality is text.
"""

from __future__ import annotations

import dataclasses
import enum

from dynin_jax.tokens import CONTROL_NAMES, Modality, TokenSpace

ROLES = ("fixed", "context", "target")
SPECIAL_TOKENS = ("bos", "eos", "soi", "eoi")  # resolved through TokenSpace.<name>_id


def fixed_token_id(token: str, space: TokenSpace) -> int:
    """Global id of a fixed span's token: a robot control name or one of SPECIAL_TOKENS."""
    if token in CONTROL_NAMES:
        return space.control_id(token)
    if token in SPECIAL_TOKENS:
        return getattr(space, f"{token}_id")
    raise ValueError(f"unknown fixed token {token!r}")


class Objective(str, enum.Enum):
    """The four training objectives; the value is the control-token name."""

    PO = "po"  # Policy: action chunk from state + instruction
    WM = "wm"  # World Modeling: next frame from state + instruction + actions
    GP = "gp"  # Goal-State Prediction: terminal frame from initial frame + instruction
    TU = "tu"  # Task Understanding: instruction from trajectory frames

    def __str__(self) -> str:  # stable across Python 3.11 / 3.12 enum formatting
        return self.value

    @classmethod
    def parse(cls, name: "str | Objective") -> "Objective":
        """Objective from 'po' / 'PO' / Objective.PO."""
        if isinstance(name, Objective):
            return name
        if isinstance(name, str):
            for o in cls:
                if name.strip().lower() == o.value:
                    return o
        raise ValueError(f"unknown objective {name!r}; expected one of "
                         f"{', '.join(o.value for o in cls)}")


@dataclasses.dataclass(frozen=True)
class Span:
    """A contiguous run of positions [start, start + length) of one modality and role.

    role: "fixed" (delimiter / control token), "context" (visible), "target" (corrupted and supervised).
    token: for fixed spans, the name of the token they hold ("po", "soi", "bos", "soact", ...).
    """

    name: str
    modality: int
    start: int
    length: int
    role: str
    token: str | None = None

    def __post_init__(self):
        if self.role not in ROLES:
            raise ValueError(f"Span {self.name!r}: role {self.role!r} not in {ROLES}")
        if self.length < 1 or self.start < 0:
            raise ValueError(f"Span {self.name!r}: start={self.start} length={self.length}; "
                             "need start >= 0 and length >= 1")
        if (self.role == "fixed") != (self.token is not None):
            raise ValueError(f"Span {self.name!r}: fixed spans (and only they) name a token; "
                             f"role={self.role!r} token={self.token!r}")

    @property
    def stop(self) -> int:
        return self.start + self.length

    @property
    def slice(self) -> slice:
        return slice(self.start, self.stop)


@dataclasses.dataclass(frozen=True)
class LayoutConfig:
    """Static span sizes shared by all objectives of a run.

    image_tokens: tokens per image (256 for 256 px MAGViT-v2, 16 in tiny).
    instruction_len: instruction span incl. BOS and EOS, EOS-padded.
    action_len: H * d_a (5 * 7 = 35).
    tu_frames: frames shown to Task Understanding.
    metadata_len: positions of the PO metadata span incl. its `<|meta|>` lead; 0 = no metadata span.
    po_goal: PO shows a goal image span.
    sensor_lens: tokens per window for each sensor type; () = no sensor spans.
    """

    image_tokens: int
    instruction_len: int
    action_len: int
    tu_frames: int = 2
    metadata_len: int = 0
    po_goal: bool = False
    sensor_lens: tuple[int, ...] = ()

    def __post_init__(self):
        object.__setattr__(self, "sensor_lens", tuple(int(s) for s in self.sensor_lens))
        minimum = {"image_tokens": 1, "instruction_len": 3, "action_len": 1, "tu_frames": 1}
        for field, lo in minimum.items():
            if int(getattr(self, field)) < lo:
                raise ValueError(f"LayoutConfig.{field}={getattr(self, field)} must be >= {lo}")
        if self.metadata_len != 0 and self.metadata_len < 2:
            raise ValueError(f"LayoutConfig.metadata_len={self.metadata_len} must be 0 (no metadata) or "
                             ">= 2 (<|meta|> plus at least one text position)")
        for m, s in enumerate(self.sensor_lens):
            if s < 1:
                raise ValueError(f"LayoutConfig.sensor_lens[{m}]={s} must be >= 1")


@dataclasses.dataclass(frozen=True)
class LayoutSpec:
    """The spans of one objective, contiguous and covering [0, length); exactly one is the target."""

    objective: Objective
    spans: tuple[Span, ...]
    length: int
    target: Span

    def __post_init__(self):
        pos = 0
        for s in self.spans:
            if s.start != pos:
                raise ValueError(f"LayoutSpec {self.objective}: span {s.name!r} starts at {s.start}, "
                                 f"expected {pos} (spans must be contiguous)")
            pos = s.stop
        if pos != self.length:
            raise ValueError(f"LayoutSpec {self.objective}: spans end at {pos}, length is {self.length}")
        names = [s.name for s in self.spans]
        if len(set(names)) != len(names):
            raise ValueError(f"LayoutSpec {self.objective}: duplicate span names in {names}")
        targets = [s for s in self.spans if s.role == "target"]
        if targets != [self.target]:
            raise ValueError(f"LayoutSpec {self.objective}: need exactly one target span equal to "
                             f"`target`; found {[s.name for s in targets]}")

    def span(self, name: str) -> Span:
        for s in self.spans:
            if s.name == name:
                return s
        raise ValueError(f"layout {self.objective} has no span {name!r}; spans: "
                         f"{', '.join(s.name for s in self.spans)}")

    def has_span(self, name: str) -> bool:
        return any(s.name == name for s in self.spans)

    @property
    def target_slice(self) -> slice:
        return self.target.slice

    @property
    def target_modality(self) -> int:
        return self.target.modality

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.spans)


class _Builder:
    """Appends spans back to back."""

    def __init__(self):
        self.spans: list[Span] = []
        self.pos = 0

    def add(self, name: str, modality: int, length: int, role: str, token: str | None = None):
        self.spans.append(Span(name, int(modality), self.pos, int(length), role, token))
        self.pos += int(length)

    def fixed(self, name: str, token: str):
        self.add(name, Modality.TEXT, 1, "fixed", token)

    def image(self, name: str, length: int, role: str):
        self.fixed(f"{name}_soi", "soi")
        self.add(name, Modality.VISION, length, role)
        self.fixed(f"{name}_eoi", "eoi")

    def action(self, length: int, role: str):
        self.fixed("action_soact", "soact")
        self.add("action", Modality.ACTION, length, role)
        self.fixed("action_eoact", "eoact")

    def build(self, objective: Objective) -> LayoutSpec:
        target = next((s for s in self.spans if s.role == "target"), None)
        if target is None:
            raise AssertionError(f"layout {objective} built without a target")
        return LayoutSpec(objective, tuple(self.spans), self.pos, target)


def make_layout(objective: "Objective | str", cfg: LayoutConfig) -> LayoutSpec:
    """The static layout of one objective (see the module docstring for the templates)."""
    objective = Objective.parse(objective)
    b = _Builder()
    b.fixed("objective", objective.value)
    if objective is Objective.TU:
        for f in range(cfg.tu_frames):
            b.image(f"frame{f}", cfg.image_tokens, "context")
        b.fixed("instruction_bos", "bos")
        b.add("instruction", Modality.TEXT, cfg.instruction_len - 1, "target")
        return b.build(objective)

    b.image("image", cfg.image_tokens, "context")
    b.add("instruction", Modality.TEXT, cfg.instruction_len, "context")
    if objective is Objective.PO:
        if cfg.metadata_len:
            b.fixed("metadata_meta", "meta")
            b.add("metadata", Modality.TEXT, cfg.metadata_len - 1, "context")
        for m, n in enumerate(cfg.sensor_lens):
            b.fixed(f"sensor{m}_sosen", "sosen")
            b.add(f"sensor{m}", Modality.SENSOR + m, n, "context")
            b.fixed(f"sensor{m}_eosen", "eosen")
        b.action(cfg.action_len, "target")
        if cfg.po_goal:
            b.image("goal_image", cfg.image_tokens, "context")
    elif objective is Objective.WM:
        b.action(cfg.action_len, "context")
        b.image("next_image", cfg.image_tokens, "target")
    elif objective is Objective.GP:
        b.image("goal_image", cfg.image_tokens, "target")
    return b.build(objective)


def make_layouts(cfg: LayoutConfig) -> dict[Objective, LayoutSpec]:
    """One layout per objective, in the order PO, WM, GP, TU."""
    return {o: make_layout(o, cfg) for o in Objective}
