"""Remasking-controller PPO throughput: env decisions/s (controller decisions = RL steps = backbone
evaluations of the sampled schedule) during whole-episode rollouts, env steps/s, and PPO update rate.

One JSON object per line (one per --num-envs value; the first iteration of each compiles and is not timed).
CPU defaults (tiny random-weight policy, 2 envs, 32 px, 3 chunks per episode):
    python benchmarks/ppo_throughput.py
GPU (the lead runs this; `small` random-weight policy, 128 px -> 256 vision tokens):
    python benchmarks/ppo_throughput.py --preset small --image-size 128 --patch 8 --num-envs 16,64 \
        --chunks 8 --iterations 3 --backend mjx --impl warp --minibatch 1024
A trained policy instead of random weights: --checkpoint runs/libero_small/train/checkpoints (its image
size and layout are used; --preset/--image-size/--patch are ignored).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks.common import emit  # noqa: E402


def _device() -> str:
    d = jax.devices()[0]
    if d.platform != "cpu":
        return f"{d.platform}:{getattr(d, 'device_kind', '')}"
    return f"cpu:{platform.processor() or 'x86'}"


def random_policy_checkpoint(directory: str, preset: str, image_size: int, patch: int) -> str:
    """A random-weight policy checkpoint of `preset` (tiny token space, color-grid images)."""
    import importlib.util

    from dynin_jax import model as model_lib
    from dynin_jax.data.samples import compute_action_stats
    from dynin_jax.data.synthetic import generate_dataset
    from dynin_jax.train import config as config_lib
    from dynin_jax.io.checkpoint import save_weights

    root = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
    spec = importlib.util.spec_from_file_location("_stage1", os.path.join(root, "configs", "stage1_oxe.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    d = mod.get_config(f"tiny,data=synthetic,preset={preset}").to_dict()
    d["layout"].update(instruction_len=128, image_tokens=(image_size // patch) ** 2)
    d["data"].update(image_size=image_size, patch=patch)
    cfg = config_lib.from_dict(d)
    mcfg = cfg.model_config()
    _, params = model_lib.init(mcfg, jax.random.key(0))
    stats = compute_action_stats(generate_dataset(0, 8, image_size=32, num_steps=8))
    return save_weights(directory, cfg, params, stats)


def bench(args, checkpoint: str, num_envs: int) -> dict:
    from dynin_jax.rl import config as rl_config
    from dynin_jax.inference import controller as ctl
    from dynin_jax.rl import ppo
    from dynin_jax.rl.rollout import collect_episodes
    from dynin_jax.rl.train import advantages, build_policy, controller_config, make_envs, policy_meta

    cfg = rl_config.from_dict({
        "policy": {"checkpoint": checkpoint, "composition": args.composition, "cache": args.cache},
        "env": {"tasks": (args.task,), "num_envs": num_envs, "backend": args.backend, "impl": args.impl,
                "max_chunks": args.chunks, "camera": "agentview"},
        "controller": {"width": args.width, "trace_dtype": args.trace_dtype},
        "ppo": {"epochs": args.ppo_epochs, "minibatch_size": args.minibatch}})
    ccfg = controller_config(cfg, policy_meta(checkpoint))
    cparams = ctl.init_params(ccfg, jax.random.key(0))
    policy = build_policy(cfg, checkpoint, ctl.Controller(ccfg, cparams, greedy=False, trace=True))
    env = make_envs(cfg, int(policy.spec.image_size))[args.task]
    tx = ppo.make_optimizer(cfg.ppo)
    opt_state = tx.init(cparams)
    step = ppo.make_update_step(cfg.ppo, tx)
    rows = []
    for it in range(args.iterations):
        t0 = time.perf_counter()
        tr, stats = collect_episodes(policy, env, jax.random.key(it), reward=cfg.reward, max_chunks=args.chunks)
        rollout_s = time.perf_counter() - t0
        t1 = time.perf_counter()
        data = tr.as_dict()
        old_logp, values = ppo.evaluate_decisions(cparams, data, chunk=cfg.ppo.minibatch_size)
        adv, ret = advantages(tr, values, num_envs, cfg.ppo.gae_lambda)
        data.update(old_log_prob=old_logp, old_value=values, advantages=adv, returns=ret)
        cparams, opt_state, _ = ppo.ppo_update(cparams, opt_state, data, jax.random.key(100 + it), cfg=cfg.ppo,
                                               update_step=step)
        jax.block_until_ready(cparams)
        update_s = time.perf_counter() - t1
        policy.set_controller_params(cparams)
        rows.append({"rollout_s": rollout_s, "update_s": update_s, "decisions": stats["decisions"],
                     "env_steps": stats["env_steps"], "chunks": int(stats["chunks"].sum()),
                     "evals_per_chunk": stats["evals_per_chunk"]})
    timed = rows[1:] or rows
    r_s = sum(r["rollout_s"] for r in timed)
    u_s = sum(r["update_s"] for r in timed)
    dec = sum(r["decisions"] for r in timed)
    return {"bench": "ppo_throughput", "device": _device(), "num_envs": num_envs, "backend": args.backend,
            "impl": args.impl if args.backend == "mjx" else "",
            "preset": policy_meta(checkpoint)["config"]["model"]["preset"],
            "image_size": int(policy.spec.image_size), "composition": args.composition, "cache": args.cache,
            "chunks_per_episode": args.chunks, "timed_iterations": len(timed),
            "decisions_per_s": dec / max(r_s, 1e-9),
            "env_steps_per_s": sum(r["env_steps"] for r in timed) / max(r_s, 1e-9),
            "chunks_per_s": sum(r["chunks"] for r in timed) / max(r_s, 1e-9),
            "evals_per_chunk": float(np.mean([r["evals_per_chunk"] for r in timed])),
            "ppo_transitions_per_s": dec * args.ppo_epochs / max(u_s, 1e-9),
            "rollout_s": round(r_s / len(timed), 3), "update_s": round(u_s / len(timed), 3),
            "first_iteration_s": round(rows[0]["rollout_s"] + rows[0]["update_s"], 3)}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default="", help="policy checkpoint (default: random weights of --preset)")
    ap.add_argument("--preset", default="tiny", help="model preset of the random-weight policy")
    ap.add_argument("--image-size", type=int, default=32)
    ap.add_argument("--patch", type=int, default=8, help="color-grid patch (image tokens = (size/patch)^2)")
    ap.add_argument("--num-envs", default="2", help="comma-separated batch sizes")
    ap.add_argument("--task", default="libero_spatial/0")
    ap.add_argument("--backend", default="c", choices=("c", "mjx"))
    ap.add_argument("--impl", default="jax", choices=("jax", "warp"))
    ap.add_argument("--chunks", type=int, default=3, help="chunks per episode (horizon)")
    ap.add_argument("--iterations", type=int, default=2, help="rollout + update rounds (the first compiles)")
    ap.add_argument("--composition", default="action_only")
    ap.add_argument("--cache", default="prefix", choices=("prefix", "none"))
    ap.add_argument("--width", type=int, default=64)
    ap.add_argument("--trace-dtype", default="float32", choices=("float32", "bfloat16", "float16"))
    ap.add_argument("--ppo-epochs", type=int, default=2)
    ap.add_argument("--minibatch", type=int, default=256)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        checkpoint = args.checkpoint or random_policy_checkpoint(os.path.join(tmp, "policy"), args.preset,
                                                                 args.image_size, args.patch)
        for n in [int(x) for x in args.num_envs.split(",") if x]:
            emit(bench(args, checkpoint, n))


if __name__ == "__main__":
    main()
