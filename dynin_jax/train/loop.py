"""The policy trainer: init (or resume), micro-steps with their objective multisets, optimizer updates; the loop
itself (logging, checkpoints, time limit, progress) is train/skeleton.py. `run(cfg, workdir)` is what `train.py`
calls.

One optimizer update = `optim.accum_steps` micro-steps; micro-step n holds the multiset A_n =
schedule.at(n); each request in it is one micro-batch of its objective, weighted lambda_o / |A_n|
(paper eq. stage1_loss), and the update applies the mean over micro-steps.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import time
from typing import Any

import jax
import numpy as np

from dynin_jax import model as model_lib
from dynin_jax.io.checkpoint import Checkpointer, CheckpointError, policy_meta, resolve_weights_path
from dynin_jax.io.files import atomic_json
from dynin_jax.objectives import Objective, ObjectiveSchedule, make_layouts, mixture_loss
from dynin_jax.objectives.policy_spec import PolicySpec
from dynin_jax.train import sharding as sh
from dynin_jax.train import config as config_lib
from dynin_jax.train.config import FIT_UPDATES, TrainConfig
from dynin_jax.train.data_feed import BatchFeed, build_feed
from dynin_jax.train.device_feed import DeviceFeed
from dynin_jax.train.optimizer import learning_rate_schedule, make_optimizer
from dynin_jax.train.skeleton import Cadence, Loop, Progress, Tick
from dynin_jax.train.step import LossSettings, make_apply_fn, make_grad_fn, without_full_attn_mask, zero_grads

log = logging.getLogger("dynin_jax.train")
BATCH_KEYS = ("tokens", "attn_mask", "action_norm", "action_norm_valid")  # what the grad fns read
MICRO_STEPS = "_micro_steps"  # per micro-step [(objective, mdm, bin_mae)], for the mixture loss


@dataclasses.dataclass
class TrainState:
    params: Any
    opt_state: Any
    step: int  # completed optimizer updates


@dataclasses.dataclass
class Trainer:
    """Holds everything one run needs; `train.loop.run` drives it."""

    cfg: TrainConfig
    workdir: str
    mesh: Any = None

    def __post_init__(self):
        cfg = self.cfg
        self.space = cfg.token_space()
        self.model_cfg = cfg.model_config()
        self.layouts = make_layouts(cfg.layout)
        self.mesh = self.mesh or sh.make_mesh(cfg.mesh)
        self.graphdef, self.abstract_params = model_lib.abstract_params(self.model_cfg)
        self.tx = make_optimizer(cfg.optim)
        self.lr = learning_rate_schedule(cfg.optim)
        self.p_shard = sh.param_shardings(self.mesh, self.abstract_params,
                                          model_lib.param_logical_axes(self.abstract_params))
        abstract_opt = jax.eval_shape(self.tx.init, self.abstract_params)
        offload = cfg.optim.offload_opt_state
        self.o_shard = sh.opt_state_shardings(self.tx, abstract_opt, self.p_shard, self.mesh,
                                              memory_kind="pinned_host" if offload else None)
        self.abstract_opt = jax.tree.map(
            lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), abstract_opt, self.o_shard)
        self.abstract_params_sharded = jax.tree.map(
            lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s),
            self.abstract_params, self.p_shard)
        self.schedule = ObjectiveSchedule(cfg.objectives.exposure, cfg.objectives.requests_per_step)
        self.settings = LossSettings(cfg.tokens.num_bins, cfg.objectives.bin_mae_beta,
                                     cfg.objectives.mask_eps)
        self.grad_fns = {obj: make_grad_fn(self.graphdef, self.layouts[obj], self.space, self.settings,
                                           self.mesh, sh.ACTIVATION_RULES, self.p_shard)
                         for obj in self.layouts}
        self.zero_grads = zero_grads(self.p_shard)
        self.apply_fn = make_apply_fn(self.tx, self.lr, opt_shardings=self.o_shard,
                                      offload_opt_state=offload)
        self.base_key = jax.random.key(cfg.run.seed + 1)
        self.ckpt = Checkpointer(os.path.join(self.workdir, "checkpoints"), keep=cfg.run.keep)
        self._feed: BatchFeed | DeviceFeed | None = None

    # ---- state ---------------------------------------------------------------------------------
    @property
    def feed(self) -> BatchFeed | DeviceFeed:
        if self._feed is None:
            self._feed = build_feed(self.cfg, self.layouts, self.mesh)
        return self._feed

    def init_state(self, key: jax.Array) -> TrainState:
        """Sharded init: params and optimizer state are created directly in their shardings."""
        mcfg, tx = self.model_cfg, self.tx

        def init(k):
            _, params = model_lib.init(mcfg, k)
            return params, tx.init(params)

        params, opt_state = jax.jit(init, out_shardings=(self.p_shard, self.o_shard))(key)
        return TrainState(params, opt_state, 0)

    def set_schedule(self, total_steps: int, save_every: int) -> None:
        """optim.total_steps = run.max_steps = total_steps and run.save_every: the cosine horizon that
        `run.fit_steps_to_s` chose. The config becomes a fixed-horizon one (fit_steps_to_s = 0), which is what
        checkpoints store; the optimizer state does not depend on the horizon, only the apply recompiles."""
        d = self.cfg.to_dict()
        d["optim"]["total_steps"] = d["run"]["max_steps"] = int(total_steps)
        d["run"]["save_every"] = int(save_every)
        d["run"]["fit_steps_to_s"] = 0.0
        self.cfg = config_lib.from_dict(d)
        self.tx = make_optimizer(self.cfg.optim)
        self.lr = learning_rate_schedule(self.cfg.optim)
        self.apply_fn = make_apply_fn(self.tx, self.lr, opt_shardings=self.o_shard,
                                      offload_opt_state=self.cfg.optim.offload_opt_state)

    def restore_or_init(self) -> TrainState:
        found = self.ckpt.restore_latest(self.abstract_params_sharded, self.abstract_opt,
                                         mode=self.cfg.run.resume_from)
        if found is not None:
            latest, (params, opt_state, meta) = found
            self._check_compatible(meta, os.path.join(self.ckpt.directory, str(latest)))
            log.info("resumed from %s/%d", self.ckpt.directory, latest)
            saved = meta.get("config", {})
            if self.cfg.run.fit_steps_to_s > 0 and saved and not saved["run"].get("fit_steps_to_s"):
                self.set_schedule(saved["optim"]["total_steps"], saved["run"]["save_every"])  # fitted before
            return TrainState(params, opt_state, int(meta["step"]))
        state = self.init_state(jax.random.key(self.cfg.run.seed))
        if self.cfg.run.init_weights_from:
            state.params = self.load_weights(self.cfg.run.init_weights_from)
        return state

    def load_weights(self, path: str):
        """Weights-only load (Stage-1 segment 2): fresh optimizer state and schedule."""
        directory, step = resolve_weights_path(path)
        src = Checkpointer(directory, keep=10**6)
        params, _, meta = src.restore(step, self.abstract_params_sharded)
        self._check_compatible(meta, os.path.join(directory, str(step)), weights_only=True)
        log.info("loaded weights from %s/%d", directory, step)
        return params

    def _check_compatible(self, meta: dict, where: str, weights_only: bool = False) -> None:
        saved_space = meta.get("token_space")
        if saved_space != self.space.to_dict():
            raise CheckpointError(f"checkpoint {where} was written with token space {saved_space}, "
                                  f"this run uses {self.space.to_dict()}")
        if not weights_only and meta.get("config", {}).get("model") != self.cfg.to_dict()["model"]:
            raise CheckpointError(f"checkpoint {where} model config {meta.get('config', {}).get('model')} "
                                  f"differs from this run's {self.cfg.to_dict()['model']}")

    def meta(self, state: TrainState) -> dict:
        meta = policy_meta(self.cfg, self.feed.action_stats, sensor_specs=getattr(self.feed, "sensor_specs", {}),
                           step=state.step, micro_step=state.step * self.cfg.optim.accum_steps)
        return {**meta, "policy_spec": PolicySpec.of(self.cfg).to_dict()}  # what Policy.load reads

    def save(self, state: TrainState) -> None:
        self.ckpt.save(state.step, state.params, state.opt_state, self.meta(state))

    # ---- one optimizer update ------------------------------------------------------------------
    def device_batch(self, obj: Objective, micro_step: int, request: int) -> dict[str, jax.Array]:
        """Request `request` of micro-step `micro_step` as sharded device arrays (BATCH_KEYS; no attn_mask
        where nothing is padded or hidden)."""
        if isinstance(self.feed, DeviceFeed):
            return self.feed.batch(obj, micro_step, request)
        host = self.feed.batch(obj, micro_step, request)
        return sh.shard_batch(without_full_attn_mask({k: host[k] for k in BATCH_KEYS}), self.mesh)

    def train_step(self, state: TrainState) -> tuple[TrainState, dict[str, jax.Array]]:
        """One optimizer update. Metrics: per objective the mean over its requests, plus grad_norm, lr."""
        cfg = self.cfg
        accum = cfg.optim.accum_steps
        grads = self.zero_grads(state.params)
        per_obj: dict[str, list[dict]] = {}
        micro_steps = []
        for a in range(accum):
            n = state.step * accum + a
            requests = self.schedule.at(n)
            micro_steps.append([])
            for r, obj in enumerate(requests):
                batch = self.device_batch(obj, n, r)
                weight = np.float32(cfg.objectives.lambda_of(obj) / len(requests) / accum)
                grads, m = self.grad_fns[obj](state.params, grads, batch, self.base_key, np.int32(n),
                                              np.int32(r), weight)
                per_obj.setdefault(obj.value, []).append(m)
                micro_steps[-1].append((obj, m["mdm"], m.get("bin_mae")))
        params, opt_state, metrics = self.apply_fn(state.params, state.opt_state, grads,
                                                   np.int32(state.step))
        for obj, ms in per_obj.items():
            for k in ms[0]:
                metrics[f"{obj}/{k}"] = [m[k] for m in ms]
        metrics[MICRO_STEPS] = micro_steps
        return TrainState(params, opt_state, state.step + 1), metrics


class MetricsWindow:
    """Averages metrics over the steps between two log lines (an objective with low exposure, such
    as TU at 5%, need not appear in every update). `loss` is the mixture loss of paper eq.
    stage1_loss averaged over the window's micro-steps (computed on host at log time)."""

    def __init__(self, lambdas: dict | None = None, beta: float = 0.0):
        self.lambdas = lambdas or {o: 1.0 for o in Objective}
        self.beta = beta
        self.values: dict[str, list] = {}
        self.micro_steps: list = []
        self.steps = 0

    def add(self, metrics: dict) -> None:
        self.steps += 1
        for k, v in metrics.items():
            if k == MICRO_STEPS:
                self.micro_steps.extend(v)
            else:
                self.values.setdefault(k, []).extend(v if isinstance(v, list) else [v])

    def mean(self) -> dict[str, float]:
        host, micro = jax.device_get((self.values, self.micro_steps))
        self.values, self.micro_steps, self.steps = {}, [], 0
        out = {k: float(np.mean(np.asarray(v, np.float64))) for k, v in host.items()}
        if micro:
            out["loss"] = float(np.mean([
                mixture_loss([(o, float(mdm), None if b is None else float(b)) for o, mdm, b in reqs],
                             self.lambdas, self.beta) for reqs in micro]))
        return out


def fitted_steps(seconds_left: float, seconds_per_update: float, done: int) -> int:
    """Updates of a run that has `done` of them and `seconds_left` to go at `seconds_per_update` (5 % kept
    for checkpoints and logging)."""
    return done + max(1, int(0.95 * max(seconds_left, 0.0) / max(seconds_per_update, 1e-9)))


def _write_config(cfg: TrainConfig, workdir: str) -> None:
    atomic_json(os.path.join(workdir, "config.json"), cfg.to_dict(), indent=2)


class _PolicySteps:
    """The policy trainer's step / row / save for the loop skeleton, and `run.fit_steps_to_s`: the first run
    times updates FIT_UPDATES[0]..FIT_UPDATES[1] and sets the cosine horizon (= max_steps) to fill its time."""

    def __init__(self, trainer: Trainer, state: TrainState, workdir: str):
        self.trainer, self.state, self.workdir = trainer, state, workdir
        cfg = trainer.cfg
        self.tokens_per_update = sum(
            trainer.layouts[o].length for a in range(cfg.optim.accum_steps)
            for o in trainer.schedule.at(a)) * cfg.data.batch_size
        self.window = MetricsWindow({o: cfg.objectives.lambda_of(o) for o in Objective},
                                    cfg.objectives.bin_mae_beta)
        self.fitting = cfg.run.fit_steps_to_s > 0  # a fresh run, or one stopped before it fitted its horizon
        self.fit_window = (state.step + FIT_UPDATES[0], state.step + FIT_UPDATES[1])
        if self.fitting and self.fit_window[1] > cfg.optim.warmup_steps:
            log.warning("run.fit_steps_to_s: fitting at update %d, after the warm-up's %d: the updates since used "
                        "the horizon %d", self.fit_window[1], cfg.optim.warmup_steps, cfg.optim.total_steps)
        self.t_fit = None
        self.loop: Loop | None = None

    def step(self, _: int) -> None:
        self.state, step_metrics = self.trainer.train_step(self.state)
        self.window.add(step_metrics)
        if self.fitting and self.state.step in self.fit_window:
            self._fit()

    def _fit(self) -> None:
        cfg, state = self.trainer.cfg, self.state
        jax.block_until_ready(state.params)
        if state.step == self.fit_window[0]:
            self.t_fit = time.perf_counter()
            return
        total = fitted_steps(cfg.run.fit_steps_to_s - self.loop.elapsed_s(),
                             (time.perf_counter() - self.t_fit) / (self.fit_window[1] - self.fit_window[0]),
                             state.step)
        if total <= cfg.optim.warmup_steps:  # the warm-up already ran on: it has to finish
            log.warning("run.fit_steps_to_s=%s leaves %d updates, fewer than the %d of the warm-up; training runs "
                        "%d", cfg.run.fit_steps_to_s, total, cfg.optim.warmup_steps, cfg.optim.warmup_steps + 1)
            total = cfg.optim.warmup_steps + 1
        log.info("run.fit_steps_to_s=%s: %d updates (cosine horizon and max_steps)", cfg.run.fit_steps_to_s, total)
        self.trainer.set_schedule(total, max(1, -(-total // 4)))
        self.fitting = False
        _write_config(self.trainer.cfg, self.workdir)
        self.loop.set_horizon(self.trainer.cfg.run.max_steps, self.trainer.cfg.run.save_every)

    def row(self, tick: Tick) -> dict[str, Any] | None:
        if not tick.log:
            return None
        metrics = self.window.mean()
        dt = tick.step_time_s()
        loss_terms = [float(v) for k, v in metrics.items() if k.endswith("/loss")]
        if not all(np.isfinite(loss_terms)):
            raise FloatingPointError(f"non-finite loss at step {tick.step}: {metrics}")
        metrics.update(step_time_s=dt, tokens_per_s=self.tokens_per_update / max(dt, 1e-9))
        return metrics

    def save(self, _: int) -> None:
        self.trainer.save(self.state)


def _loss_postfix(row: dict[str, Any]) -> dict[str, str]:
    return {k.replace("/loss", ""): f"{v:.3f}" for k, v in row.items() if k.endswith("/loss")}


def run(cfg: TrainConfig, workdir: str) -> dict[str, Any]:
    """Train until `run.max_steps` optimizer updates; returns the last logged metrics."""
    os.makedirs(workdir, exist_ok=True)
    trainer = Trainer(cfg, workdir)
    state = trainer.restore_or_init()
    cfg = trainer.cfg  # a resumed fitted run: its fitted horizon
    _write_config(cfg, workdir)
    n_params = model_lib.count_params(state.params)
    log.info("model %s: %.2fM params; mesh %s", cfg.model.preset, n_params / 1e6, dict(trainer.mesh.shape))
    steps = _PolicySteps(trainer, state, workdir)
    r = cfg.run
    steps.loop = Loop(workdir, Cadence(r.max_steps, r.log_every, r.save_every, time_limit_s=r.time_limit_s,
                                       deadline_unix=r.deadline_unix),
                      start=state.step, tensorboard=r.tensorboard and jax.process_index() == 0,
                      progress=Progress("train", "step", _loss_postfix) if r.progress and jax.process_index() == 0
                      else None)
    return steps.loop.run(steps.step, steps.row, steps.save, close=(trainer.ckpt.close,))
