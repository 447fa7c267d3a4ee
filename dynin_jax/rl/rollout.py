"""Whole-episode rollouts of the frozen policy on batched mjx_libero envs, one RL step per denoising
step (paper eq. online_rl_transition).

Each environment step replans one action chunk: the Policy query decodes it under the sampling
controller (schedule 'controller', trace on), every backbone evaluation of that query is one
controller decision, and the chunk's `execute_steps` actions then run in the envs. Rewards follow
eq. online_rl_objective:

    every decision                    -eta_den            (one backbone evaluation each: sum = eta_den K_t)
    the last decision of a chunk      + r_env(chunk) - eta_step
    discount to the next decision     gamma after a chunk's last decision, 1 inside a chunk

r_env(chunk) is the env reward summed over the executed actions (1 at the first step whose goal holds).
An episode ends when the env is done (success or its step limit) or after `max_chunks` chunks (the
finite horizon T_env of the objective; no bootstrap).

    tr, stats = collect_episodes(policy, env, key, reward=RewardConfig(eta_den=0.01), camera="agentview")
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import numpy as np

from dynin_jax.envs.mjx_libero.physics.controller import env_actions_from_standard


@dataclasses.dataclass(frozen=True)
class RewardConfig:
    """eta_den: cost per backbone evaluation; eta_step: cost per environment step (chunk);
    gamma: discount per environment step."""

    eta_den: float = 0.01
    eta_step: float = 0.0
    gamma: float = 0.99

    def __post_init__(self):
        if not 0.0 <= self.gamma <= 1.0:
            raise ValueError(f"reward.gamma={self.gamma} must be in [0, 1]")
        if self.eta_den < 0 or self.eta_step < 0:
            raise ValueError(f"reward.eta_den={self.eta_den} and reward.eta_step={self.eta_step} must be >= 0")


@dataclasses.dataclass
class Transitions:
    """Flat per-decision arrays (N decisions, env-major and in time order within each env):
    features f[N, T, F], masked bool[N, T], count int32[N], order int32[N, T], reward f32[N],
    discount f32[N], done bool[N] (episode ends after this decision), env int32[N], chunk_end bool[N]."""

    features: np.ndarray
    masked: np.ndarray
    count: np.ndarray
    order: np.ndarray
    reward: np.ndarray
    discount: np.ndarray
    done: np.ndarray
    env: np.ndarray
    chunk_end: np.ndarray

    def __len__(self) -> int:
        return int(self.count.shape[0])

    def as_dict(self) -> dict[str, np.ndarray]:
        return dataclasses.asdict(self)

    def sequences(self, num_envs: int) -> np.ndarray:
        """int[E, S_max]: flat indices of each env's decisions in time order, -1 padded."""
        counts = np.bincount(self.env, minlength=num_envs)
        s_max = max(int(counts.max()) if counts.size else 0, 1)
        out = np.full((num_envs, s_max), -1, np.int64)
        start = 0
        for e in range(num_envs):  # rows are env-major already
            out[e, :counts[e]] = np.arange(start, start + counts[e])
            start += counts[e]
        return out


def _env_image(obs: dict, camera: str) -> np.ndarray:
    key = f"{camera}_image"
    if key not in obs:
        raise ValueError(f"env observation has no {key!r} (keys {sorted(obs)}); make the env with "
                         f"cameras=({camera!r},)")
    return np.asarray(obs[key])


def collect_episodes(policy, env, key, *, reward: RewardConfig, camera: str = "agentview",
                     max_chunks: int = 0, instruction: str | None = None, init_ids=None
                     ) -> tuple[Transitions, dict[str, Any]]:
    """Run one episode in each of the env's N instances with the policy's (sampling, tracing)
    controller. policy: an `inference.Policy` built with a `Controller(greedy=False, trace=True)`.
    max_chunks: horizon in chunks (0 = until every env is done). Returns the transitions and per-episode
    statistics: env_return f32[N], success bool[N], chunks int[N], evals_per_chunk (mean over executed
    chunks), decisions, env_steps, shaped_return f32[N] (undiscounted sum of rewards)."""
    if policy.controller is None or not policy.controller.trace:
        raise ValueError("collect_episodes needs a Policy with a tracing controller "
                         "(controller=Controller(..., greedy=False, trace=True))")
    n = env.num_envs
    k_reset, k_act = jax.random.split(key)
    state = env.reset(jax.random.split(k_reset, n), init_ids=init_ids)
    obs = env.observe(state)
    policy.reset()
    text = instruction or env.instruction
    exec_steps = int(policy.execution.execute_steps or policy.horizon)
    limit = max_chunks if max_chunks > 0 else -(-int(env.max_steps) // exec_steps)
    done = np.asarray(state.done, bool).copy()
    parts: list[dict] = []
    env_return = np.zeros(n, np.float32)
    chunks = np.zeros(n, np.int64)
    evals_sum = 0
    env_steps = 0
    for c in range(limit):
        alive = ~done
        if not alive.any():
            break
        # the policy speaks the training data's interface (gripper 1 = open); the env's gripper +1 closes
        proprio = np.asarray(obs["state"], np.float32) if getattr(policy, "needs_proprio", False) else None
        actions = env_actions_from_standard(policy.act(_env_image(obs, camera), text, proprio=proprio,
                                                       key=jax.random.fold_in(k_act, c)))
        out = policy.last_output
        tr = jax.device_get(out.trace)
        evals = np.asarray(out.evals[policy.composer.policy_layout_name])
        r_chunk = np.zeros(n, np.float32)
        live = alive.copy()
        for j in range(exec_steps):
            state, obs, r, d, _ = env.step(state, actions[:, j])
            r_chunk += np.asarray(r, np.float32) * live
            env_steps += int(live.sum())
            live &= ~np.asarray(d, bool)
            if not live.any():
                break
        now_done = np.asarray(state.done, bool) | (c == limit - 1)
        valid = np.asarray(tr["valid"], bool) & alive[None]                         # [cap, N]
        n_dec = valid.sum(0)
        e_idx, s_idx = np.nonzero(valid.T)                                           # env-major, time order
        last = s_idx == n_dec[e_idx] - 1
        # evaluations after the action span is done (joint compositions: the next-state span may still
        # be decoding) cost eta_den too, charged to the chunk's last decision
        extra = np.maximum(evals - n_dec, 0)[e_idx]
        rew = np.where(last, r_chunk[e_idx] - reward.eta_step - reward.eta_den * extra, 0.0) - reward.eta_den
        parts.append({
            "features": np.asarray(tr["features"])[s_idx, e_idx], "masked": np.asarray(tr["masked"])[s_idx, e_idx],
            "count": np.asarray(tr["count"], np.int32)[s_idx, e_idx],
            "order": np.asarray(tr["order"], np.int32)[s_idx, e_idx],
            "reward": rew.astype(np.float32), "discount": np.where(last, reward.gamma, 1.0).astype(np.float32),
            "done": last & now_done[e_idx], "env": e_idx.astype(np.int32), "chunk_end": last,
            "_t": np.full(e_idx.shape, c, np.int64), "_s": s_idx})
        env_return += r_chunk
        chunks += alive
        evals_sum += int(evals[alive].sum())
        done = done | now_done
    if not parts:
        raise ValueError("collect_episodes: every env was done at reset")
    cat = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    order = np.lexsort((cat.pop("_s"), cat.pop("_t"), cat["env"]))
    tr = Transitions(**{k: v[order] for k, v in cat.items()})
    stats = {"env_return": env_return, "success": np.asarray(state.success, bool).copy(), "chunks": chunks,
             "evals_per_chunk": evals_sum / max(int(chunks.sum()), 1), "decisions": len(tr),
             "env_steps": env_steps,
             "shaped_return": np.bincount(tr.env, weights=tr.reward, minlength=n).astype(np.float32)}
    return tr, stats
