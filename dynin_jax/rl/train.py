"""PPO training of the remasking controller with the policy frozen: `python train.py --config
configs/rl_remask.py` (train.py dispatches kind='rl' here), on train/'s loop skeleton.

Each iteration: one episode in every env of a batched mjx_libero task (tasks in turn), the policy
decoding with the sampling controller (`rollout.collect_episodes`); the decisions are re-scored
under the current parameters (old log-probs, values), GAE, then PPO epochs. Only the controller
and its value head are optimized; the policy's parameters are never handed to the optimizer.
Outputs: `workdir/metrics.jsonl` (return, env_return, success, evals_per_chunk, approx_kl,
clip_frac, entropy, value_loss, decisions_per_s, ...), Orbax checkpoints
`workdir/checkpoints/<iteration>/` (params = the controller, opt_state, meta with its config), which
`Policy.load(ckpt, controller=workdir + "/checkpoints")` loads for greedy decoding.
"""

from __future__ import annotations

import logging
import os
import time
from typing import Any, Mapping

import jax
import numpy as np

from dynin_jax.envs import mjx_libero
from dynin_jax.inference import controller as ctl
from dynin_jax.inference.decode_settings import DecodeSettings, SpanSchedule
from dynin_jax.inference.policy import ExecutionSettings, Policy
from dynin_jax.io.checkpoint import Checkpointer, read_meta_at
from dynin_jax.rl import config as config_lib
from dynin_jax.rl import ppo
from dynin_jax.rl.rollout import collect_episodes
from dynin_jax.train.skeleton import Cadence, Loop, Progress, Tick, restore_or_init

log = logging.getLogger("dynin_jax.rl")


def policy_meta(checkpoint: str) -> dict[str, Any]:
    """The meta item of a policy checkpoint (model config, config, token space, statistics)."""
    return read_meta_at(checkpoint)


def controller_config(cfg: config_lib.RLConfig, meta: Mapping[str, Any]) -> ctl.ControllerConfig:
    c = cfg.controller
    return ctl.ControllerConfig(hidden_dim=int(meta["model_config"]["d_model"]),
                                action_len=int(meta["config"]["layout"]["action_len"]), width=c.width,
                                conf_prior=c.conf_prior, trace_dtype=c.trace_dtype)


def build_policy(cfg: config_lib.RLConfig, checkpoint: str, controller: ctl.Controller) -> Policy:
    """The frozen policy decoding with `controller` (sampling + tracing for rollouts)."""
    decode = DecodeSettings(action=SpanSchedule("controller", temperature=cfg.policy.token_temperature),
                            cache=cfg.policy.cache)
    return Policy.load(checkpoint, source=cfg.policy.source or None, composition=cfg.policy.composition,
                       decode=decode, execution=ExecutionSettings(execute_steps=cfg.policy.execute_steps),
                       controller=controller, seed=cfg.run.seed)


def make_envs(cfg: config_lib.RLConfig, image_size: int) -> dict:
    e = cfg.env
    return {t: mjx_libero.make(t, num_envs=e.num_envs, backend=e.backend, impl=e.impl, cameras=(e.camera,),
                               image_size=e.image_size or image_size, init=e.init) for t in e.tasks}


def advantages(tr, values: np.ndarray, num_envs: int, lam: float) -> tuple[np.ndarray, np.ndarray]:
    """GAE over each env's decision sequence: (advantages f32[N], returns f32[N])."""
    seq = tr.sequences(num_envs)
    s_pad = 1 << max(int(seq.shape[1]) - 1, 0).bit_length()   # power-of-two lengths: few GAE compilations
    seq = np.pad(seq, ((0, 0), (0, s_pad - seq.shape[1])), constant_values=-1)
    pad = seq < 0
    idx = np.where(pad, 0, seq)
    r = np.where(pad, 0.0, tr.reward[idx])
    v = np.where(pad, 0.0, values[idx])
    d = np.where(pad, 1.0, tr.discount[idx])
    done = np.where(pad, True, tr.done[idx])
    adv, ret = jax.device_get(ppo.gae(r, v, d, done, lam))
    out_adv = np.zeros(len(tr), np.float32)
    out_ret = np.zeros(len(tr), np.float32)
    out_adv[seq[~pad]] = adv[~pad]
    out_ret[seq[~pad]] = ret[~pad]
    return out_adv, out_ret


class _PPOSteps:
    """The controller's parameters and optimizer state, with the loop skeleton's step / row / save: iteration i
    is one rollout on task i % len(env.tasks), its GAE and the PPO epochs."""

    def __init__(self, cfg: config_lib.RLConfig, ccfg: ctl.ControllerConfig, cparams, opt_state, tx, policy: Policy,
                 envs: Mapping[str, Any], checkpoint: str, ckpt: Checkpointer, on_save=None):
        self.cfg, self.ccfg, self.cparams, self.opt_state = cfg, ccfg, cparams, opt_state
        self.policy, self.envs, self.checkpoint, self.ckpt, self.on_save = policy, envs, checkpoint, ckpt, on_save
        self.update_step = ppo.make_update_step(cfg.ppo, tx)
        self.base_key = jax.random.key(cfg.run.seed + 1)
        self.last: dict[str, Any] = {}  # the iteration's row

    def step(self, it: int) -> None:
        cfg = self.cfg
        k_roll, k_ppo = jax.random.split(jax.random.fold_in(self.base_key, it))
        task = cfg.env.tasks[it % len(cfg.env.tasks)]
        env = self.envs[task]
        t0 = time.perf_counter()
        tr, stats = collect_episodes(self.policy, env, k_roll, reward=cfg.reward, camera=cfg.env.camera,
                                     max_chunks=cfg.env.max_chunks)
        rollout_s = time.perf_counter() - t0
        data = tr.as_dict()
        old_logp, values = ppo.evaluate_decisions(self.cparams, data, chunk=cfg.ppo.minibatch_size)
        adv, ret = advantages(tr, values, env.num_envs, cfg.ppo.gae_lambda)
        data.update(old_log_prob=old_logp, old_value=values, advantages=adv, returns=ret)
        t1 = time.perf_counter()
        self.cparams, self.opt_state, m = ppo.ppo_update(self.cparams, self.opt_state, data, k_ppo, cfg=cfg.ppo,
                                                         update_step=self.update_step)
        update_s = time.perf_counter() - t1
        self.policy.set_controller_params(self.cparams)
        row = {"return": float(stats["shaped_return"].mean()), "env_return": float(stats["env_return"].mean()),
               "success": float(stats["success"].mean()), "evals_per_chunk": float(stats["evals_per_chunk"]),
               "chunks": float(stats["chunks"].mean()), "decisions": int(stats["decisions"]),
               "decisions_per_s": stats["decisions"] / max(rollout_s, 1e-9),
               "remask_count": float(tr.count.mean()), "explained_variance": ppo.explained_variance(values, ret),
               "rollout_s": rollout_s, "update_s": update_s, **m}
        if not np.isfinite(row["loss"]):
            raise FloatingPointError(f"non-finite PPO loss at iteration {it + 1}: {row}")
        self.last = {"task": task, **row}

    def row(self, tick: Tick) -> dict[str, Any] | None:
        return self.last if tick.log else None

    def save(self, it: int) -> None:
        cfg = self.cfg
        self.ckpt.save(it, self.cparams, self.opt_state, ctl.controller_meta(
            self.ccfg, it, policy_checkpoint=os.path.abspath(self.checkpoint), composition=cfg.policy.composition,
            config=cfg.to_dict()))
        if self.on_save is not None:
            self.on_save(it, self.cparams)


def _postfix(row: dict[str, Any]) -> dict[str, str]:
    return {k: f"{row[k]:.3f}" for k in ("return", "success", "evals_per_chunk", "approx_kl", "clip_frac")}


def run(cfg: config_lib.RLConfig | Mapping[str, Any], workdir: str, *, policy_checkpoint: str | None = None,
        envs: Mapping[str, Any] | None = None, on_save=None) -> dict[str, Any]:
    """Train (or resume) the controller for `run.iterations` iterations; returns the last metrics row.
    policy_checkpoint overrides `policy.checkpoint`; envs: {task: Env} to reuse (tests, benchmarks);
    on_save(iteration, controller params) is called with the in-memory parameters of every saved iteration."""
    if not isinstance(cfg, config_lib.RLConfig):
        cfg = config_lib.from_dict(cfg)
    checkpoint = policy_checkpoint or cfg.policy.checkpoint
    if not checkpoint:
        raise ValueError("policy.checkpoint is empty: give a trained policy checkpoint (or run through "
                         "train.py, which trains policy.train on the fly)")
    os.makedirs(workdir, exist_ok=True)
    ccfg = controller_config(cfg, policy_meta(checkpoint))
    tx = ppo.make_optimizer(cfg.ppo)
    ckpt = Checkpointer(os.path.join(workdir, "checkpoints"), keep=cfg.run.keep)
    cparams, opt_state, start = restore_or_init(ckpt, tx, lambda: ctl.init_params(ccfg, jax.random.key(cfg.run.seed)),
                                                lambda: ctl.abstract_params(ccfg), "controller training")
    policy = build_policy(cfg, checkpoint, ctl.Controller(ccfg, cparams, greedy=False, trace=True))
    envs = dict(envs) if envs is not None else make_envs(cfg, int(policy.spec.image_size))
    steps = _PPOSteps(cfg, ccfg, cparams, opt_state, tx, policy, envs, checkpoint, ckpt, on_save)
    r = cfg.run
    loop = Loop(workdir, Cadence(r.iterations, r.log_every, r.save_every), start=start, tensorboard=r.tensorboard,
                progress=Progress("rl", "iter", _postfix) if r.progress else None)
    return loop.run(steps.step, steps.row, steps.save, close=(ckpt.close,))
