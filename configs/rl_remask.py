r"""Online RL of the remasking schedule (paper §4.3.3, SPEC §8): PPO for the count-and-position
controller on batched mjx_libero rollouts, the diffusion policy and tokenizers frozen.

Run (tiny, CPU, about a minute: a tiny policy trained on the fly for a few steps, 2 envs, 32 px,
3 chunks per episode, 4 iterations):
  python train.py --config configs/rl_remask.py:tiny --workdir runs/rl_tiny

Run (a trained policy, e.g. the `small` LIBERO one, GPU):
  python train.py --config configs/rl_remask.py:policy=runs/libero_small/train/checkpoints,suite=spatial \
      --workdir runs/rl_spatial
Then evaluate with the greedy controller:
  python evaluate.py --env mjx_libero --checkpoint CKPT --schedule controller --controller runs/rl_spatial/checkpoints

Variants (comma-separated): `tiny`, `policy=PATH` (policy checkpoint), `suite=spatial|object|goal|long`
(its 10 tasks in turn) or `tasks=libero_spatial/0+libero_object/3`, `envs=N`, `iterations=N`,
`chunks=N` (horizon in chunks; 0 = the task's step limit), `eta_den=X`, `eta_step=X`,
`backend=c|mjx`, `composition=NAME`. Any field: --config.ppo.lr=1e-4 etc.
Rewards: r_env - eta_den K_t - eta_step per environment step (K_t = backbone evaluations of the chunk).
"""

import importlib.util
import os

import ml_collections

from dynin_jax.io.config import parse_variants

SUITES = {"spatial": "libero_spatial", "object": "libero_object", "goal": "libero_goal", "long": "libero_10"}


def _tiny_policy_train_config() -> dict:
    """Stage-1 tiny config, Policy objective only, a few steps: the frozen policy of the tiny run."""
    path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "stage1_oxe.py")
    spec = importlib.util.spec_from_file_location("_stage1_oxe_for_rl", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    d = mod.get_config("tiny,data=synthetic").to_dict()
    d["layout"]["instruction_len"] = 128   # LIBERO instructions are up to ~110 bytes
    d["objectives"].update(exposure={"po": 1.0}, requests_per_step=1)
    d["optim"].update(total_steps=20, warmup_steps=2, accum_steps=1)
    d["data"].update(num_episodes=32)
    d["run"].update(max_steps=20, log_every=10, save_every=20, keep=1, progress=False, tensorboard=False)
    return d


def get_config(arg: str = ""):
    args = parse_variants(arg, {"tiny": bool, "policy": str, "suite": str, "tasks": str, "envs": int,
                                "iterations": int, "chunks": int, "eta_den": float, "eta_step": float,
                                "backend": str, "composition": str})
    c = ml_collections.ConfigDict()
    c.kind = "rl"  # train.py dispatches on this to dynin_jax.rl.train.run
    c.policy = dict(checkpoint="", source="", composition="goal_guided", cache="prefix", token_temperature=0.0,
                    execute_steps=0, train={})
    c.env = dict(tasks=("libero_spatial/0",), num_envs=16, backend="c", impl="jax", image_size=0,
                 camera="agentview", init="random", max_chunks=0)
    c.controller = dict(width=64, conf_prior=4.0, trace_dtype="float32")
    # eta_den: 35 evaluations cost 0.35 per chunk, well under the success reward of 1
    c.reward = dict(eta_den=0.01, eta_step=0.0, gamma=0.99)
    c.ppo = dict(lr=1e-3, clip_eps=0.2, epochs=4, minibatch_size=512, gae_lambda=0.95, value_coef=0.5,
                 entropy_coef=0.001, value_clip=0.0, max_grad_norm=0.5, normalize_advantages=True, target_kl=0.05)
    c.run = dict(iterations=200, log_every=1, save_every=10, keep=3, seed=0, progress=True, tensorboard=False)

    if args.get("tiny"):
        # Everything that shrinks the run for a laptop CPU sits here, in one place.
        c.policy.update(composition="action_only", train=_tiny_policy_train_config())
        c.env.update(num_envs=2, max_chunks=3)
        c.controller.update(width=32)
        c.ppo.update(lr=3e-3, epochs=2, minibatch_size=64)  # 40 iterations: 5.3 -> 1.0 evals per chunk
        c.run.update(iterations=4, save_every=2, keep=2)
    if "policy" in args:
        c.policy.checkpoint = args["policy"]
    if "suite" in args:
        suite = SUITES.get(args["suite"], args["suite"])
        c.env.tasks = tuple(f"{suite}/{i}" for i in range(10))
    if "tasks" in args:
        c.env.tasks = tuple(t for t in args["tasks"].split("+") if t)
    for key, section, field in (("envs", "env", "num_envs"), ("iterations", "run", "iterations"),
                                ("chunks", "env", "max_chunks"), ("eta_den", "reward", "eta_den"),
                                ("eta_step", "reward", "eta_step"), ("backend", "env", "backend"),
                                ("composition", "policy", "composition")):
        if key in args:
            c[section][field] = args[key]
    return c
