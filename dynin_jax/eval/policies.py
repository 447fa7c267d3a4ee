"""Main-process side of the checkpoint policy: loading it from the flags, and querying it per lane group.

Each group gets its own shallow copy of the policy, so the per-env goal cache of goal-guided
compositions (`Policy._goals`, indexed by batch row) belongs to one fixed batch; parameters and compiled
programs are shared.
"""

from __future__ import annotations

import copy
import dataclasses
import time

import jax
import numpy as np

from dynin_jax.envs.mjx_libero.physics.controller import env_actions_from_standard
from dynin_jax.eval.config import EvalConfig
from dynin_jax.inference import ACTION_PRESETS, DecodeSettings, ExecutionSettings, Policy, SpanSchedule
from dynin_jax.inference.controller import load_controller


def decode_settings(cfg: EvalConfig):
    """--decode or --schedule/--block/--tau -> DecodeSettings (None when no flag is given: the policy's default)."""
    if cfg.decode is not None:
        action = ACTION_PRESETS[cfg.decode]
        if cfg.tau is not None and action.kind == "threshold":
            action = dataclasses.replace(action, tau=cfg.tau)
        return DecodeSettings(action=action)
    if cfg.schedule is None and cfg.block is None and cfg.tau is None:
        return None
    kind = cfg.schedule or "threshold"
    if kind == "base":
        action = SpanSchedule("base", tokens_per_step=1, block_len=cfg.block or 0)
    elif kind == "threshold":
        action = SpanSchedule("threshold", tau=0.9 if cfg.tau is None else cfg.tau,
                              block_len=7 if cfg.block is None else cfg.block)
    elif kind == "controller":
        action = ACTION_PRESETS["controller"]
        if cfg.block is not None:
            action = dataclasses.replace(action, block_len=cfg.block)
    else:  # cosine: DecodeSettings rejects it for action spans with a message saying why
        action = SpanSchedule(kind, tau=0.9 if cfg.tau is None else cfg.tau, block_len=cfg.block or 0)
    try:
        return DecodeSettings(action=action)
    except ValueError as e:
        raise ValueError(f"--schedule {kind}: {e}") from e


def load_policy(cfg: EvalConfig):
    """Policy.load with the flags; every failure is a ValueError naming the flag (before any rollout)."""
    kw = {}
    if cfg.composition is not None:
        kw["composition"] = cfg.composition
    decode = decode_settings(cfg)
    if decode is not None:
        kw["decode"] = decode
    if cfg.execute_steps is not None:
        kw["execution"] = ExecutionSettings(execute_steps=cfg.execute_steps)
    if cfg.controller:
        try:
            kw["controller"] = load_controller(cfg.controller)
        except (ValueError, OSError) as e:
            raise ValueError(f"--controller {cfg.controller}: {e}") from e
    try:
        return Policy.load(cfg.checkpoint, source=cfg.source, seed=cfg.seed, **kw)
    except ValueError as e:
        raise ValueError(f"--checkpoint {cfg.checkpoint}: {e}") from e
    except Exception as e:  # noqa: BLE001 - orbax/IO errors: say which flag and what was wrong
        raise ValueError(f"--checkpoint {cfg.checkpoint}: cannot load the policy ({type(e).__name__}: {e})") from e


def check_instructions(policy, texts: dict) -> None:
    """texts: {what: instruction}; each must fit the checkpoint's instruction span (checked before rollouts)."""
    enc = getattr(policy, "encode_instructions", None)
    if not callable(enc):
        return
    for what, text in texts.items():
        try:
            enc([text], 1)
        except ValueError as e:
            raise ValueError(f"{what}: the instruction {text!r} does not fit the checkpoint: {e}") from e


def policy_horizon(policy) -> int:
    return int(policy.horizon)


def policy_execute_steps(policy, override: int | None) -> int:
    h = policy_horizon(policy)
    k = override or getattr(getattr(policy, "execution", None), "execute_steps", 0) or h
    if not 1 <= k <= h:
        raise ValueError(f"--execute-steps={k} must be in 1..{h} (the policy's action horizon)")
    return int(k)


def policy_image_size(policy) -> int:
    size = getattr(policy, "image_size", None)
    if size is None:
        size = policy.spec.image_size
    return int(size)


def _fresh(policy, group: int):
    p = copy.copy(policy)
    for attr in ("_goals", "_has_goal"):
        if hasattr(p, attr):
            setattr(p, attr, None)
    if hasattr(p, "last_metrics"):
        p.last_metrics = {}
    key = getattr(policy, "_key", None)
    if key is not None and group:
        p._key = jax.random.fold_in(key, group)
    return p


class PolicyDriver:
    """Batched queries for lane groups: act(group, images per lane, instructions per lane)."""

    def __init__(self, policy, num_groups: int, execute_steps: int):
        self.policies = [_fresh(policy, g) if num_groups > 1 else policy for g in range(num_groups)]
        self.k = execute_steps
        self.calls = 0
        self.seconds = 0.0

    def reset(self, group: int, rows) -> None:
        p = self.policies[group]
        if hasattr(p, "reset"):
            p.reset(np.asarray(rows))

    def act(self, group: int, images: np.ndarray, instructions: list[str], proprio: np.ndarray | None = None):
        """images uint8[B, H, W, 3] (+ proprio float32[B, p] for policies that take it) -> (float32[B, k, 7]
        actions to execute, metrics dict)."""
        p = self.policies[group]
        t0 = time.perf_counter()
        kw = {} if proprio is None else {"proprio": proprio}
        chunk = np.asarray(p.act(images, instructions, **kw), np.float32)
        self.seconds += time.perf_counter() - t0
        self.calls += 1
        if chunk.ndim != 3 or chunk.shape[0] != images.shape[0] or chunk.shape[2] != 7:
            raise ValueError(f"policy.act returned {chunk.shape}, expected [{images.shape[0]}, H, 7]")
        if not np.all(np.isfinite(chunk)):
            raise ValueError("policy.act returned non-finite actions")
        return env_chunk(p, chunk[:, : self.k]), dict(getattr(p, "last_metrics", {}) or {})


def env_chunk(policy, chunk) -> np.ndarray:
    """A policy's actions float[..., 7] -> LIBERO env actions in [-1, 1]. Checkpoint policies speak the
    training data's interface (`action_convention = 'standard'`: gripper in [0, 1], 1 = open), which the
    env reads with the opposite sign (+1 closes); built-in and fake policies already speak the env's."""
    chunk = np.asarray(chunk, np.float32)
    convention = getattr(policy, "action_convention", "env")
    if convention == "standard":
        chunk = env_actions_from_standard(chunk)
    elif convention != "env":
        raise ValueError(f"policy.action_convention must be 'standard' or 'env', got {convention!r}")
    return np.clip(chunk, -1.0, 1.0)
