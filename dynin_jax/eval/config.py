"""What an evaluation runs: `EvalConfig` (the CLI flags), its checks, and the work units it expands to.

A *unit* is one task under one *condition* (clean, one LIBERO-Plus perturbation, or one instruction
track); it is also the resume unit (`tasks/<suite>__<index>[__<condition>].json`). Everything here is
checked before any environment is built, so bad flags fail in seconds.
"""

from __future__ import annotations

import dataclasses
import os
import re
from typing import Any

from dynin_jax.envs.mjx_libero import perturb, render, tasks
from dynin_jax.envs.mjx_libero.tasks import instructions
from dynin_jax.inference.compose import composition_spec
from dynin_jax.inference.decode_settings import ACTION_PRESETS
from dynin_jax.io.names import did_you_mean

POLICIES = ("checkpoint", "expert", "random")
SCHEDULES = ("base", "threshold", "cosine", "controller")
WORKER_KINDS = ("thread", "process")
PERTURB_MODES = ("separate", "combined")
NUM_INIT_STATES = 50
# Fields that change what an episode does: a stored task result is reused only when they all match.
RESULT_FIELDS = ("env", "policy", "checkpoint", "composition", "decode", "schedule", "block", "tau", "controller",
                 "execute_steps", "episodes", "backend", "impl", "renderer", "image_size", "seed", "source")


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """One evaluation (see evaluate.py --help). Lists are tuples; None = "the default"."""

    out: str
    env: str = "mjx_libero"
    policy: str = "checkpoint"            # 'checkpoint' (needs `checkpoint`) | 'expert' | 'random'
    checkpoint: str | None = None
    source: str | None = None             # which action statistics of the checkpoint
    suites: tuple | None = None           # short or full names; None = every suite of tasks.SUITES
    tasks: tuple | None = None            # task indices (every suite); None = all
    episodes: int = NUM_INIT_STATES
    composition: str | None = None        # None = the policy's default (goal_guided)
    decode: str | None = None             # DecodeSettings.preset name ('base', 'bl1', 'bl7', 'bl35')
    schedule: str | None = None
    block: int | None = None
    tau: float | None = None
    controller: str | None = None
    execute_steps: int | None = None      # None = the policy's ExecutionSettings (whole chunk when 0)
    perturb: str | None = None            # 'camera=2,light=1'
    perturb_mode: str = "separate"        # one condition per family, or all families together
    clean: bool = False                   # also run the unperturbed condition next to perturbations
    instructions: tuple | None = None     # instruction tracks; None = the env's instruction
    num_envs: int = 50                    # environments in flight, over all concurrent tasks
    envs_per_task: int | None = None      # None = min(episodes, ceil(num_envs / 2)) (two lanes ping-pong)
    groups: int = 2                       # policy batches that alternate (overlap env steps and queries)
    workers: int = 1                      # env workers (each owns whole lanes: renderer thread affinity)
    worker_kind: str = "thread"           # 'thread' | 'process' (true parallel C MuJoCo)
    backend: str = "c"
    impl: str = "jax"                     # MJX implementation (backend mjx): jax | warp (GPU batch renderer)
    renderer: str = "auto"                # auto | cpu | warp (backend c + warp: C physics, MJX-Warp frames)
    image_size: int | None = None         # None = the checkpoint's data.image_size (128 without one)
    videos: int = 0                       # first N successes and N failures per task
    video_fps: int = 20
    seed: int = 0
    overwrite: bool = False
    progress: bool = True
    deadline_unix: float = 0.0            # no task starts after this wall-clock time (time.time()); 0 = none

    def __post_init__(self):
        # the Python API takes lists or 'a,b' strings too (recipes pass config values straight through)
        for name, cast in (("suites", str), ("tasks", int), ("instructions", str)):
            v = getattr(self, name)
            if isinstance(v, str):
                v = read_json_list(v.replace("+", ","), name, cast)
            elif v is not None:
                v = tuple(cast(x) if name == "tasks" and isinstance(x, str) else x for x in v) or None
            object.__setattr__(self, name, v)

    def replace(self, **kw) -> "EvalConfig":
        return dataclasses.replace(self, **kw)

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()}

    def fingerprint(self) -> dict:
        d = self.to_dict()
        return {k: d[k] for k in RESULT_FIELDS}


@dataclasses.dataclass(frozen=True)
class Condition:
    """name: 'clean' | 'camera=2' | 'camera=2,light=1' | 'track=indirect' | 'camera=2+track=indirect'."""

    name: str = "clean"
    perturb: str | None = None
    family: str | None = None
    track: str | None = None

    @property
    def slug(self) -> str:
        return "" if self.name == "clean" else re.sub(r"[^A-Za-z0-9]+", "-", self.name).strip("-")


@dataclasses.dataclass(frozen=True)
class Unit:
    suite: str
    index: int
    condition: Condition = Condition()

    @property
    def task_name(self) -> str:
        return f"{self.suite}/{self.index}"

    @property
    def key(self) -> str:
        slug = self.condition.slug
        return f"{self.suite}__{self.index}" + (f"__{slug}" if slug else "")

    @property
    def short_suite(self) -> str:
        return short_suite(self.suite)


def check_source(source: str | None, available, checkpoint: str) -> None:
    """--source against the action-statistics sources a checkpoint holds (`available`): needed when it holds
    several, and then one of them."""
    available = sorted(available)
    if source is None:
        if len(available) > 1:
            raise ValueError(f"--checkpoint {checkpoint} holds action statistics for several sources "
                             f"({', '.join(available)}); choose one with --source NAME")
        return
    if available and source not in available:
        raise ValueError(f"--source {source!r}: --checkpoint {checkpoint} has action statistics for "
                         f"{', '.join(available)}{did_you_mean(source, available)}")


def suite_aliases() -> dict:
    return dict(tasks.SUITE_ALIASES)


def short_suite(suite: str) -> str:
    for short, full in suite_aliases().items():
        if full == suite:
            return short
    return suite


def resolve_suites(names) -> tuple:
    """Short ('spatial') or full ('libero_spatial') names -> full names of tasks.SUITES, in the given order."""
    available = tuple(tasks.SUITES)
    aliases = {k: v for k, v in suite_aliases().items() if v in available}
    if names is None:
        return available
    out = []
    for n in names:
        full = aliases.get(n, n)
        if full not in available:
            known = sorted(aliases) + list(available)
            raise ValueError(f"--suites: unknown suite {n!r}; available: {', '.join(known)}{did_you_mean(n, known)}")
        if full not in out:
            out.append(full)
    if not out:
        raise ValueError("--suites is empty")
    return tuple(out)


def perturb_families(spec: str) -> list[tuple[str, int]]:
    """'camera=2,light=1' -> [('camera', 2), ('light', 1)] after perturb.parse_perturb accepted it."""
    p = perturb.parse_perturb(spec)
    fams = [(f, int(getattr(p, f, 0) or 0)) for f in perturb.FAMILIES]
    return [(f, lv) for f, lv in fams if lv]


def conditions(cfg: EvalConfig) -> list[Condition]:
    """The conditions of `cfg`, validated (unknown perturbation families / tracks raise here)."""
    if cfg.perturb_mode not in PERTURB_MODES:
        raise ValueError(f"--perturb-mode must be one of {PERTURB_MODES}, got {cfg.perturb_mode!r}")
    base: list[Condition] = []
    if cfg.perturb:
        fams = perturb_families(cfg.perturb)
        if not fams:
            raise ValueError(f"--perturb {cfg.perturb!r} turns no family on (levels are 1..5; 0 = off)")
        if cfg.clean:
            base.append(Condition())
        if cfg.perturb_mode == "combined" or len(fams) == 1:
            spec = ",".join(f"{f}={lv}" for f, lv in fams)
            base.append(Condition(name=spec, perturb=spec, family=fams[0][0] if len(fams) == 1 else "combined"))
        else:
            base += [Condition(name=f"{f}={lv}", perturb=f"{f}={lv}", family=f) for f, lv in fams]
    else:
        base.append(Condition())
    if not cfg.instructions:
        return base
    tracks = tuple(instructions.TRACKS)
    for t in cfg.instructions:
        if t not in tracks:
            raise ValueError(f"--instructions: unknown track {t!r}; available: {', '.join(tracks)}"
                             f"{did_you_mean(t, tracks)}")
    out = []
    for c in base:
        for t in cfg.instructions:
            name = f"track={t}" if c.name == "clean" else f"{c.name}+track={t}"
            out.append(dataclasses.replace(c, name=name, track=t))
    return out


def units(cfg: EvalConfig) -> list[Unit]:
    """Every (condition, suite, task) of the evaluation, condition-major then suite order then index."""
    suites = resolve_suites(cfg.suites)
    conds = conditions(cfg)
    out = []
    for c in conds:
        for s in suites:
            n = len(tasks.suite_tasks(s))
            idx = range(n) if cfg.tasks is None else cfg.tasks
            for i in idx:
                if not isinstance(i, int) or not 0 <= i < n:
                    raise ValueError(f"--tasks: task index {i!r} is outside suite {s} (0..{n - 1})")
                out.append(Unit(s, int(i), c))
    return out


def validate(cfg: EvalConfig) -> None:
    """Flag checks that need nothing loaded (the checkpoint is checked when the policy loads)."""
    if cfg.env != "mjx_libero":
        raise ValueError(f"--env must be 'mjx_libero', got {cfg.env!r}")
    if cfg.policy not in POLICIES:
        raise ValueError(f"--policy must be one of {POLICIES[1:]} (or give --checkpoint), got {cfg.policy!r}"
                         f"{did_you_mean(cfg.policy, POLICIES)}")
    if cfg.policy == "checkpoint":
        if not cfg.checkpoint:
            raise ValueError("give --checkpoint DIR, or --policy expert|random for a built-in policy")
        if not os.path.isdir(cfg.checkpoint):
            raise ValueError(f"--checkpoint {cfg.checkpoint}: no such directory")
    elif cfg.checkpoint:
        raise ValueError(f"--policy {cfg.policy} runs without a checkpoint; drop --checkpoint {cfg.checkpoint}")
    policy_flags = {"composition": cfg.composition, "decode": cfg.decode, "schedule": cfg.schedule, "block": cfg.block, "tau": cfg.tau,
                    "controller": cfg.controller}
    if cfg.policy != "checkpoint":
        used = [k for k, v in policy_flags.items() if v is not None]
        if used:
            raise ValueError(f"--{used[0]} applies to a checkpoint policy, not --policy {cfg.policy}")
    if cfg.decode is not None:
        if cfg.decode not in ACTION_PRESETS:
            raise ValueError(f"--decode must be one of {sorted(ACTION_PRESETS)}, got {cfg.decode!r}"
                             f"{did_you_mean(cfg.decode, ACTION_PRESETS)}")
        if cfg.schedule is not None or cfg.block is not None:
            raise ValueError("--decode PRESET sets the whole action schedule; drop --schedule/--block (or --decode)")
    if cfg.schedule is not None and cfg.schedule not in SCHEDULES:
        raise ValueError(f"--schedule must be one of {SCHEDULES}, got {cfg.schedule!r}"
                         f"{did_you_mean(cfg.schedule, SCHEDULES)}")
    if "controller" in (cfg.schedule, cfg.decode) and not cfg.controller:
        raise ValueError("--schedule controller needs --controller CKPT (the trained remasking controller)")
    if cfg.controller and "controller" not in (cfg.schedule, cfg.decode):
        raise ValueError(f"--controller is used by --schedule controller, not --schedule {cfg.schedule}")
    if cfg.composition is not None:
        composition_spec(cfg.composition)
    if cfg.block is not None and cfg.block < 0:
        raise ValueError(f"--block must be >= 0 (0 = the whole chunk), got {cfg.block}")
    if cfg.tau is not None and not 0.0 < cfg.tau <= 1.0:
        raise ValueError(f"--tau must be in (0, 1], got {cfg.tau}")
    if not 1 <= cfg.episodes <= NUM_INIT_STATES:
        raise ValueError(f"--episodes must be in 1..{NUM_INIT_STATES} (LIBERO protocol: trial i starts from "
                         f"stored initial state i, and each task has {NUM_INIT_STATES}), got {cfg.episodes}")
    if cfg.execute_steps is not None and cfg.execute_steps < 1:
        raise ValueError(f"--execute-steps must be >= 1, got {cfg.execute_steps}")
    for name in ("num_envs", "groups", "workers"):
        if getattr(cfg, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(cfg, name)}")
    if cfg.envs_per_task is not None and not 1 <= cfg.envs_per_task <= cfg.num_envs:
        raise ValueError(f"--envs-per-task must be in 1..--num-envs ({cfg.num_envs}), got {cfg.envs_per_task}")
    if cfg.worker_kind not in WORKER_KINDS:
        raise ValueError(f"--worker-kind must be one of {WORKER_KINDS}, got {cfg.worker_kind!r}")
    if cfg.backend not in ("c", "mjx"):
        raise ValueError(f"--backend must be 'c' or 'mjx', got {cfg.backend!r}")
    if cfg.impl not in ("jax", "warp"):
        raise ValueError(f"--impl must be 'jax' or 'warp', got {cfg.impl!r}")
    if cfg.impl == "warp" and cfg.backend != "mjx":
        raise ValueError("--impl warp is an MJX implementation: use it with --backend mjx")
    if cfg.renderer not in render.RENDERERS:
        raise ValueError(f"--renderer must be 'auto', 'cpu' or 'warp', got {cfg.renderer!r}")
    if cfg.renderer == "cpu" and cfg.impl == "warp":
        raise ValueError("--impl warp renders with the MJX-Warp renderer; --renderer cpu needs --impl jax or --backend c")
    if cfg.videos < 0:
        raise ValueError(f"--videos must be >= 0, got {cfg.videos}")
    if cfg.image_size is not None:
        render.check_size(cfg.image_size)


def lane_size(cfg: EvalConfig) -> int:
    """Environments per concurrently running task (one batched env per lane)."""
    if cfg.envs_per_task is not None:
        return min(cfg.envs_per_task, cfg.episodes)
    return max(1, min(cfg.episodes, -(-cfg.num_envs // 2) if cfg.num_envs >= 2 else 1))


def read_json_list(text: str | None, name: str, cast=str) -> tuple | None:
    """'0,3' -> (0, 3); None/'' -> None."""
    if text is None or text == "" or text == "all":
        return None
    out = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        try:
            out.append(cast(part))
        except ValueError:
            raise ValueError(f"--{name}: {part!r} is not a valid {cast.__name__}") from None
    return tuple(out)


def as_jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): as_jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [as_jsonable(v) for v in x]
    if hasattr(x, "item") and callable(x.item):
        return x.item()
    return x
