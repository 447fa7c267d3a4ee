"""Typed configuration of the remasking-controller PPO run (`configs/rl_remask.py`, kind='rl').

Sections:
  policy      the frozen policy: checkpoint, composition, decode cache, token temperature, execute steps;
              `train` (a stage-1 TrainConfig dict) lets train.py train a tiny one on the fly when
              `checkpoint` is empty
  env         mjx_libero tasks, batch size, backend, image size, camera, initial states, horizon
  controller  width, confidence prior, recorded feature dtype
  reward      eta_den, eta_step, gamma
  ppo         `dynin_jax.rl.ppo.PPOConfig`
  run         iterations, logging, checkpoints, seed, progress bar

Every field is checked when the sections are built (types in `config_section`, names and ranges here), so
train.py rejects a bad config before it trains the on-the-fly policy or builds an environment.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

from dynin_jax.envs.mjx_libero.env import INIT_MODES
from dynin_jax.envs.mjx_libero.scene import CAMERAS
from dynin_jax.envs.mjx_libero.tasks import get_task
from dynin_jax.inference.compose import COMPOSITIONS
from dynin_jax.inference.controller import TRACE_DTYPES
from dynin_jax.inference.decode_settings import CACHE_MODES
from dynin_jax.io.config import ConfigError, check_choice, check_ranges, config_section, plain
from dynin_jax.io.names import did_you_mean
from dynin_jax.rl.ppo import PPOConfig
from dynin_jax.rl.rollout import RewardConfig


@dataclasses.dataclass(frozen=True)
class PolicySection:
    checkpoint: str = ""
    source: str = ""                    # action-statistics entry of the checkpoint ('' = its only one)
    composition: str = "goal_guided"
    cache: str = "prefix"
    token_temperature: float = 0.0      # 0 = argmax tokens; the controller samples from its own key
    execute_steps: int = 0              # actions of each chunk executed before replanning (0 = all)
    train: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        check_choice("policy.composition", self.composition, tuple(COMPOSITIONS))
        check_choice("policy.cache", self.cache, CACHE_MODES)
        check_ranges("policy", self, {"token_temperature": ">= 0", "execute_steps": ">= 0"})


@dataclasses.dataclass(frozen=True)
class EnvSection:
    tasks: tuple = ("libero_spatial/0",)
    num_envs: int = 16
    backend: str = "c"
    impl: str = "jax"
    image_size: int = 0                 # 0 = the policy's data.image_size
    camera: str = "agentview"
    init: str = "random"  # PPO rollouts from fresh layouts: the 50 stored states stay for evaluation
    max_chunks: int = 0                 # horizon in chunks; 0 = the task's step limit

    def __post_init__(self):
        if not self.tasks:
            raise ConfigError("env.tasks must name at least one task, e.g. ('libero_spatial/0',)")
        for i, t in enumerate(self.tasks):
            try:
                get_task(t)
            except ValueError as e:
                raise ConfigError(f"env.tasks[{i}]: {e}") from None
        check_ranges("env", self, {"num_envs": ">= 1", "max_chunks": ">= 0", "image_size": ">= 0"})
        check_choice("env.backend", self.backend, ("c", "mjx"))
        check_choice("env.impl", self.impl, ("jax", "warp"))
        check_choice("env.camera", self.camera, CAMERAS)
        check_choice("env.init", self.init, INIT_MODES)


@dataclasses.dataclass(frozen=True)
class ControllerSection:
    width: int = 64
    conf_prior: float = 4.0
    trace_dtype: str = "float32"

    def __post_init__(self):
        check_ranges("controller", self, {"width": ">= 1", "conf_prior": ">= 0"})
        check_choice("controller.trace_dtype", self.trace_dtype, TRACE_DTYPES)


@dataclasses.dataclass(frozen=True)
class RunSection:
    iterations: int = 200               # rollout + PPO update rounds
    log_every: int = 1
    save_every: int = 10
    keep: int = 3
    seed: int = 0
    progress: bool = True
    tensorboard: bool = False

    def __post_init__(self):
        check_ranges("run", self, {"iterations": ">= 1", "log_every": ">= 1", "save_every": ">= 1", "keep": ">= 1",
                                   "seed": ">= 0"})


_SECTIONS = {"policy": PolicySection, "env": EnvSection, "controller": ControllerSection,
             "reward": RewardConfig, "ppo": PPOConfig, "run": RunSection}


@dataclasses.dataclass(frozen=True)
class RLConfig:
    policy: PolicySection
    env: EnvSection
    controller: ControllerSection
    reward: RewardConfig
    ppo: PPOConfig
    run: RunSection

    def to_dict(self) -> dict[str, Any]:
        return {"kind": "rl", **{name: plain(dataclasses.asdict(getattr(self, name))) for name in _SECTIONS}}


def from_dict(d: Mapping[str, Any]) -> RLConfig:
    """RLConfig from a nested mapping (`ConfigDict.to_dict()`); `kind` must be 'rl' if present."""
    d = dict(d)
    kind = d.pop("kind", "rl")
    if kind != "rl":
        raise ValueError(f"config kind={kind!r}; the remasking-controller run needs kind='rl'")
    unknown = [k for k in d if k not in _SECTIONS]
    if unknown:
        raise ConfigError(f"unknown rl config sections {unknown}; expected {sorted(_SECTIONS)}"
                          f"{did_you_mean(unknown[0], _SECTIONS)}")
    sections = {}
    for name, cls in _SECTIONS.items():
        try:
            sections[name] = config_section(name, cls, d.get(name, {}) or {}, "rl config")
        except ConfigError:
            raise
        except ValueError as e:  # PPOConfig / RewardConfig checks: their messages name the field
            raise ConfigError(str(e)) from None
    ppo = sections["ppo"]
    check_ranges("ppo", ppo, {"value_coef": ">= 0", "entropy_coef": ">= 0", "value_clip": ">= 0",
                              "max_grad_norm": "> 0", "target_kl": ">= 0"})
    return RLConfig(**sections)
