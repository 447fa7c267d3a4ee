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
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

from dynin_jax.config_variants import config_section, plain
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


@dataclasses.dataclass(frozen=True)
class EnvSection:
    tasks: tuple = ("libero_spatial/0",)
    num_envs: int = 16
    backend: str = "c"
    impl: str = "jax"
    image_size: int = 0                 # 0 = the policy's data.image_size
    camera: str = "agentview"
    init: str = "fixed"
    max_chunks: int = 0                 # horizon in chunks; 0 = the task's step limit

    def __post_init__(self):
        if not self.tasks:
            raise ValueError("env.tasks must name at least one task, e.g. ('libero_spatial/0',)")
        if self.num_envs < 1 or self.max_chunks < 0 or self.image_size < 0:
            raise ValueError(f"env.num_envs={self.num_envs} must be >= 1, env.max_chunks={self.max_chunks} "
                             f"and env.image_size={self.image_size} >= 0")


@dataclasses.dataclass(frozen=True)
class ControllerSection:
    width: int = 64
    conf_prior: float = 4.0
    trace_dtype: str = "float32"


@dataclasses.dataclass(frozen=True)
class RunSection:
    iterations: int = 200               # rollout + PPO update rounds
    log_every: int = 1
    save_every: int = 10
    keep: int = 3
    seed: int = 0
    progress: bool = True
    tensorboard: bool = False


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
        raise ValueError(f"unknown rl config sections {unknown}; expected {sorted(_SECTIONS)}")
    return RLConfig(**{name: config_section(name, cls, d.get(name, {}) or {}, "rl config")
                        for name, cls in _SECTIONS.items()})
