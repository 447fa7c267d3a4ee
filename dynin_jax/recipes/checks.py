"""Up-front checks of a LIBERO recipe config (configs/libero_small.py with its `--set` overrides): every section's
fields and the typed configs its stages build, before any stage runs, so a bad value never costs a collect stage.

The sections stay plain dicts in the recipe; the dataclasses here only describe and check them
(`config_section`: unknown keys, types; `__post_init__`: ranges and names). Every failure is a ValueError
naming the field (`ConfigError` where this module raises it).
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any, Callable, Mapping

from dynin_jax.envs.mjx_libero import render
from dynin_jax.envs.mjx_libero.tasks import SUITE_ALIASES, SUITES, suite_tasks
from dynin_jax.envs.mjx_libero.tasks.init_states import MAX_DEMOS_PER_TASK
from dynin_jax.eval import config as eval_config
from dynin_jax.inference.compose import COMPOSITIONS
from dynin_jax.inference.decode_settings import ACTION_PRESETS, CACHE_MODES
from dynin_jax.io.config import ConfigError, check_choice, check_ranges, config_section
from dynin_jax.tokens import TokenSpace
from dynin_jax.train import config as train_config
from dynin_jax.train.tokenizer import config as tokenizer_config

TOKENIZER_KINDS = ("lfq", "color_grid")


@dataclasses.dataclass(frozen=True)
class TopLevel:
    name: str
    suites: str
    collect: Mapping[str, Any]
    tokenizer: Mapping[str, Any]
    train: Mapping[str, Any]
    pipeline: Mapping[str, Any]
    evaluate: Mapping[str, Any]
    report: Mapping[str, Any]
    ablation: str = ""
    config_spec: str = ""


@dataclasses.dataclass(frozen=True)
class CollectSection:
    episodes_per_task: int
    heldout_per_task: int
    tasks: str
    num_envs: int
    image_size: int
    backend: str
    impl: str
    renderer: str
    only_success: bool
    workers: int
    source: str
    init: str = "random"  # recipes/demos.py TaskJob.init: 'random' fresh layouts, 'fixed' the stored states

    def __post_init__(self):
        check_choice("collect.init", self.init, ("fixed", "random"))
        most = 50 if self.init == "fixed" else MAX_DEMOS_PER_TASK  # stored states / demo seeds per task
        check_ranges("collect", self, {"episodes_per_task": f"[1, {most}]", "num_envs": ">= 1", "workers": ">= 0"})
        if not 0 <= self.heldout_per_task < self.episodes_per_task:
            raise ConfigError(f"collect.heldout_per_task={self.heldout_per_task} must be in [0, "
                              f"collect.episodes_per_task={self.episodes_per_task})")
        check_choice("collect.backend", self.backend, ("c", "mjx"))
        check_choice("collect.impl", self.impl, ("jax", "warp"))
        check_choice("collect.renderer", self.renderer, render.RENDERERS)
        try:
            render.check_size(self.image_size)
        except ValueError as e:
            raise ConfigError(f"collect.{e}") from None
        if not self.source:
            raise ConfigError("collect.source is empty; expected the shard source name (e.g. 'mjx_libero')")


@dataclasses.dataclass(frozen=True)
class TokenizerSection:
    kind: str
    patch: int
    max_frames: int
    frame_stride: int
    heldout_frames: int
    token_cache: bool
    config: Mapping[str, Any]

    def __post_init__(self):
        check_choice("tokenizer.kind", self.kind, TOKENIZER_KINDS)
        check_ranges("tokenizer", self, {"patch": ">= 1", "max_frames": ">= 1", "frame_stride": ">= 1",
                                         "heldout_frames": ">= 1"})


@dataclasses.dataclass(frozen=True)
class PipelineSection:
    """train/data_feed.py PIPELINE_DEFAULTS, the options of the demo shard root's pipeline.json."""

    cameras: tuple[str, ...] = ("primary",)
    num_groups: int = 8
    threads: int = 0
    prefetch: int = 2
    augment: bool = False
    ranks_per_process: int | None = None
    mixture: Any = None
    num_records: int | None = None
    block: int = 1
    window: int = 4096
    workers: int = 0

    def __post_init__(self):
        check_ranges("pipeline", self, {"num_groups": ">= 1", "threads": ">= 0", "prefetch": ">= 0",
                                        "block": ">= 1", "window": ">= 1", "workers": ">= 0"})
        for f in ("ranks_per_process", "num_records"):
            if getattr(self, f) is not None:
                check_ranges("pipeline", self, {f: ">= 1"})
        if not self.cameras:
            raise ConfigError("pipeline.cameras is empty; expected camera roles such as ['primary']")


@dataclasses.dataclass(frozen=True)
class OfflineSection:
    samples_per_episode: int
    batch: int
    decodes: tuple[str, ...]
    no_cache: bool
    compositions: tuple[str, ...]
    image_metrics: bool

    def __post_init__(self):
        check_ranges("evaluate.offline", self, {"samples_per_episode": ">= 1", "batch": ">= 1"})
        for i, d in enumerate(self.decodes):
            check_choice(f"evaluate.offline.decodes[{i}]", d, tuple(ACTION_PRESETS))
        for i, c in enumerate(self.compositions):
            check_choice(f"evaluate.offline.compositions[{i}]", c, tuple(COMPOSITIONS))


def check_recipe_config(cfg: Mapping[str, Any], workdir: str, *, eval_kwargs: Callable[..., dict]):
    """Every field of the recipe config `cfg`, for a run in `workdir` (nothing is read or written there);
    returns the TrainConfig of the train stage (for `train.preflight.check_devices`). eval_kwargs: the
    recipe's (setting, evaluate section, ...) -> EvalConfig kwargs."""
    top = config_section("recipe", TopLevel, cfg, "recipe config")
    suites = _suites(top.suites)
    collect = config_section("collect", CollectSection, top.collect, "recipe config")
    _task_indices(collect.tasks, suites)
    tok = config_section("tokenizer", TokenizerSection, top.tokenizer, "recipe config")
    config_section("pipeline", PipelineSection, top.pipeline, "recipe config")
    try:
        tcfg = tokenizer_config.from_dict(dict(tok.config))
    except ValueError as e:
        raise ConfigError(f"tokenizer.config: {e}") from None
    train = _train_config(top.train, tok, workdir)
    _check_tokenizer_fits(tok, tcfg, train)
    _check_evaluate(top.evaluate, suites, collect.tasks, workdir, eval_kwargs)
    return train


def _suites(spec) -> list[str]:
    names = list(SUITES) if spec == "all" else [s for s in str(spec).replace(",", "+").split("+") if s]
    if not names:
        raise ConfigError(f"suites={spec!r} names no suite; expected 'all' or e.g. 'spatial+object'")
    for s in names:
        check_choice("suites", s, tuple(SUITE_ALIASES) + tuple(SUITES))
    return [SUITE_ALIASES.get(s, s) for s in names]


def _task_indices(spec: str, suites: list[str]) -> None:
    parts = [p.strip() for p in str(spec).split(",") if p.strip()]
    if not all(p.isdigit() for p in parts):
        raise ConfigError(f"collect.tasks={spec!r}; expected task indices like '0,3' (or '' for all)")
    idx = tuple(int(p) for p in parts)
    for s in suites:
        n = len(suite_tasks(s))
        bad = [i for i in idx if i >= n]
        if bad:
            raise ConfigError(f"collect.tasks: index {bad[0]} is outside {s}'s {n} tasks (0..{n - 1})")


def _train_config(train: Mapping[str, Any], tok: TokenizerSection, workdir: str):
    """The TrainConfig the train stage builds (its data path and vision tokenizer as Recipe.train_config
    fills them in)."""
    d = {k: (dict(v) if isinstance(v, Mapping) else v) for k, v in train.items()}
    if not isinstance(d.get("data"), dict):
        raise ConfigError("train.data must be a config section")
    d["data"].update(path=os.path.join(workdir, "shards"), patch=tok.patch,
                     vision_tokenizer="color_grid" if tok.kind == "color_grid" else os.path.join(workdir, "tokenizer"))
    try:
        return train_config.from_dict(d)
    except ValueError as e:
        raise ConfigError(f"train: {e}") from None


def _check_tokenizer_fits(tok: TokenizerSection, tcfg, train) -> None:
    size = train.data.image_size
    if tok.kind == "lfq":
        if tcfg.data.image_size != size:
            raise ConfigError(f"tokenizer.config.data.image_size={tcfg.data.image_size} != "
                              f"train.data.image_size={size}")
        per_image = tcfg.magvit_config().num_tokens(size, size)
        codes, vision = tcfg.magvit_config().codebook_size, TokenSpace.by_name(train.tokens.space).vision_size
        if codes > vision:
            raise ConfigError(f"tokenizer.config.model.bits gives {codes} codes but train.tokens.space="
                              f"{train.tokens.space!r} has vision_size={vision}")
        what = f"the LFQ tokenizer (downsample {tcfg.model.downsample})"
    else:
        if size % tok.patch:
            raise ConfigError(f"train.data.image_size={size} is not a multiple of tokenizer.patch={tok.patch}")
        per_image, what = (size // tok.patch) ** 2, f"tokenizer.patch={tok.patch}"
    if per_image != train.layout.image_tokens:
        raise ConfigError(f"train.layout.image_tokens={train.layout.image_tokens} but train.data.image_size={size} "
                          f"with {what} gives {per_image} tokens per frame")


def _check_evaluate(e: Mapping[str, Any], suites: list[str], tasks, workdir: str, eval_kwargs) -> None:
    if not isinstance(e.get("settings"), (list, tuple)) or not e["settings"]:
        raise ConfigError("evaluate.settings must list at least one rollout setting")
    if not isinstance(e.get("offline"), Mapping):
        raise ConfigError("evaluate.offline must be a config section")
    config_section("evaluate.offline", OfflineSection, e["offline"], "recipe config")
    short = [eval_config.short_suite(s) for s in suites]
    names = set()
    for i, s in enumerate(e["settings"]):
        where = f"evaluate.settings[{i}]"
        if not isinstance(s, Mapping) or not {"name", "composition", "decode"} <= set(s):
            raise ConfigError(f"{where} must be a mapping with name, composition and decode, got {s!r}")
        if s["name"] in names:
            raise ConfigError(f"{where}: name {s['name']!r} is used twice (each setting has its own results)")
        names.add(s["name"])
        check_choice(f"{where}.cache", s.get("cache") or "prefix", CACHE_MODES)
        try:
            kw = eval_kwargs(s, e, checkpoint=".", out=os.path.join(workdir, "evaluate"), suites=short,
                             tasks=tasks)
            ecfg = eval_config.EvalConfig(**kw)
            eval_config.validate(ecfg)  # checkpoint '.': the trained one does not exist yet
            eval_config.units(ecfg)
        except (KeyError, TypeError) as e_:
            raise ConfigError(f"{where} ({s['name']}): missing or bad field {e_}") from None
        except ValueError as e_:
            raise ConfigError(f"{where} ({s['name']}): {e_}") from None
