r"""Wall time of a batched mjx_libero evaluation (issue 9: 2000 episodes of a `small` policy < 10 min on one H100).

One JSON object per line: wall_s (everything, as evaluate.py), rollout_s (wall minus policy compilation),
episodes, env_steps (slot steps: every env of every lane step), env_steps_per_s, live_env_steps (steps of
live episodes), env_utilisation (live / slot steps), policy queries, queries_per_s, the
time the main thread spent in policy queries and waiting for env workers (overlap = both well below
wall), and the success macro-average. `--compare-serial` also runs the same evaluation with one policy
group and one worker (env steps and queries alternate) as the baseline.

CPU defaults (a couple of minutes on 2 cores): real C-MuJoCo envs, a fake policy that sleeps
`--fake-query-ms` per query, 2 spatial tasks x 4 episodes:
    python benchmarks/eval_wall.py --compare-serial
GPU (the lead; one H100, 16 cores): the trained small policy, all 4 suites x 10 tasks x 50 episodes:
    python benchmarks/eval_wall.py --checkpoint runs/libero_small/checkpoints --suites spatial,object,goal,long \
        --tasks all --episodes 50 --num-envs 500 --envs-per-task 50 --groups 2 --workers 14 --worker-kind process \
        --decode bl7 --execute-steps 5 --out runs/eval_wall_small
  without a trained checkpoint, `--random-weights configs/libero_small.py` builds the same model with random
  weights (threshold schedules then realize ~35 evals per chunk: an upper bound on query cost);
  the expert: `--policy expert --num-envs 700 --envs-per-task 50 --workers 14 --worker-kind process`.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))


def _device() -> str:
    import jax
    d = jax.devices()[0]
    return f"{d.platform}:{getattr(d, 'device_kind', '')}" if d.platform != "cpu" else \
        f"cpu:{platform.processor() or 'x86'}x{os.cpu_count()}"


def random_weights_policy(config_path: str, args):
    """A Policy over random weights of the config's train section (color-grid vision tokenizer)."""
    import importlib.util

    import jax

    from dynin_jax import model as model_lib
    from dynin_jax.eval.policies import decode_settings
    from dynin_jax.eval.config import EvalConfig
    from dynin_jax.inference.policy import ExecutionSettings, Policy
    from dynin_jax.tokenizers.action import ActionStats
    from dynin_jax.train import config as config_lib
    path, _, variant = config_path.partition(":")
    spec = importlib.util.spec_from_file_location("bench_cfg", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    c = mod.get_config(variant)
    d = (c.train if "train" in c else c).to_dict()
    d["data"]["vision_tokenizer"] = "color_grid"
    if jax.default_backend() != "gpu":
        d["model"]["attention_impl"] = "xla"
    cfg = config_lib.from_dict(d)
    mcfg = cfg.model_config()
    graphdef, params = model_lib.init(mcfg, jax.random.key(0))
    stats = ActionStats(low=(-1.0,) * 6 + (0.0,), high=(1.0,) * 6 + (1.0,))
    ecfg = EvalConfig(out="", policy="checkpoint", decode=args.decode, schedule=args.schedule, block=args.block,
                      tau=args.tau)
    kw = {}
    if decode_settings(ecfg) is not None:
        kw["decode"] = decode_settings(ecfg)
    if args.composition:
        kw["composition"] = args.composition
    return Policy(params, graphdef, cfg.token_space(), cfg, stats,
                  execution=ExecutionSettings(execute_steps=args.execute_steps or 0), **kw)


def _round(x, nd):
    return None if x is None else round(x, nd)


def run_once(label: str, cfg, env_factory=None, policy=None) -> dict:
    from dynin_jax.eval.runner import run_evaluation
    s = run_evaluation(cfg, env_factory=env_factory, policy=policy)
    t = s["timing"]
    run_s = s["wall_s"] - t.get("warmup_s", 0.0)      # rollouts only (policy compilation excluded)
    row = {"run": label, "device": _device(), "wall_s": round(s["wall_s"], 2), "rollout_s": round(run_s, 2),
           "episodes": s["episodes"], "env_steps": s["env_steps"], "env_steps_per_s": round(s["env_steps"] / run_s, 1),
           "live_env_steps": s.get("live_env_steps"), "env_utilisation": _round(s.get("env_utilisation"), 4),
           "policy_queries": t["policy_queries"], "queries_per_s": round(t["policy_queries"] / run_s, 2),
           "policy_s": round(t["policy_s"], 2), "env_wait_s": round(t["env_wait_s"], 2),
           "warmup_s": round(t.get("warmup_s", 0.0), 2),
           "macro_average": s["macro_average"], "per_suite": s["per_suite"],
           "num_envs": cfg.num_envs, "lane_size": s["lane_size"], "groups": cfg.groups, "workers": cfg.workers,
           "worker_kind": cfg.worker_kind, "execute_steps": s["execute_steps"]}
    for k in ("query_ms", "evals_per_chunk"):
        if k in s["latency"]:
            row[k] = {kk: round(v, 2) for kk, v in s["latency"][k].items()}
    print(json.dumps(row), flush=True)
    return row


def main(argv=None) -> int:
    from dynin_jax.envs.mjx_libero.render import RENDERERS
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", default="fake", choices=("fake", "expert", "random", "checkpoint"))
    ap.add_argument("--checkpoint")
    ap.add_argument("--random-weights", help="CONFIG[:variant] (e.g. configs/libero_small.py): random-weight policy")
    ap.add_argument("--fake-query-ms", type=float, default=20.0, help="--policy fake: sleep per query")
    ap.add_argument("--fake-env", action="store_true", help="FakeEnv instead of mjx_libero (harness overhead only)")
    ap.add_argument("--suites", default="spatial")
    ap.add_argument("--tasks", default="0,1", help="comma list or 'all'")
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--num-envs", type=int, default=4)
    ap.add_argument("--envs-per-task", type=int)
    ap.add_argument("--groups", type=int, default=2)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--worker-kind", default="thread", choices=("thread", "process"))
    ap.add_argument("--backend", default="c")
    ap.add_argument("--impl", default="jax", help="--backend mjx: jax | warp (MJX-Warp physics + batch renderer)")
    ap.add_argument("--renderer", default="auto", choices=RENDERERS,
                    help="warp with --backend c: C MuJoCo workers posed into the MJX-Warp renderer")
    ap.add_argument("--execute-steps", type=int)
    ap.add_argument("--composition")
    ap.add_argument("--decode")
    ap.add_argument("--schedule")
    ap.add_argument("--block", type=int)
    ap.add_argument("--tau", type=float)
    ap.add_argument("--image-size", type=int, default=None)
    ap.add_argument("--compare-serial", action="store_true", help="also run groups=1, workers=1 (alternating)")
    ap.add_argument("--out", help="output directory (default: a temporary one, removed afterwards)")
    args = ap.parse_args(argv)

    from dynin_jax.eval.config import EvalConfig, read_json_list
    out = args.out or tempfile.mkdtemp(prefix="eval_wall_")
    env_factory, policy, kind = None, None, args.policy
    if args.fake_env:
        from dynin_jax.eval.fakes import FakeEnvFactory
        env_factory = FakeEnvFactory(max_steps=40)
    if args.random_weights:
        policy, kind = random_weights_policy(args.random_weights, args), "checkpoint"
    elif args.policy == "fake":
        from dynin_jax.eval.fakes import FakePolicy
        policy, kind = FakePolicy(horizon=5, image_size=args.image_size or 128,
                                  sleep_s=args.fake_query_ms / 1e3, query_ms=args.fake_query_ms), "checkpoint"
    pol_flags = {}
    if kind == "checkpoint" and policy is None:
        pol_flags = dict(checkpoint=args.checkpoint, composition=args.composition, decode=args.decode,
                         schedule=args.schedule, block=args.block, tau=args.tau)
    cfg = EvalConfig(out=out, policy=kind, suites=read_json_list(args.suites, "suites"),
                     tasks=read_json_list(args.tasks, "tasks", int), episodes=args.episodes, num_envs=args.num_envs,
                     envs_per_task=args.envs_per_task, groups=args.groups, workers=args.workers,
                     worker_kind=args.worker_kind, backend=args.backend, impl=args.impl, renderer=args.renderer,
                     execute_steps=args.execute_steps,
                     image_size=args.image_size if policy is None else None, overwrite=True, progress=False,
                     **pol_flags)
    if kind == "checkpoint" and policy is None:
        from dynin_jax.eval.policies import load_policy
        policy = load_policy(cfg)
    try:
        from dynin_jax.eval.runner import run_evaluation
        t0 = time.perf_counter()   # untimed warm-up: imports, EGL contexts, policy compilation
        run_evaluation(cfg.replace(tasks=(cfg.tasks or (0,))[:1], episodes=1, out=os.path.join(out, "warm")),
                       env_factory=env_factory, policy=policy)
        print(json.dumps({"run": "warmup", "wall_s": round(time.perf_counter() - t0, 2)}), flush=True)
        run_once("overlapped", cfg, env_factory, policy)
        if args.compare_serial:
            run_once("serial", cfg.replace(groups=1, workers=1, out=os.path.join(out, "serial")), env_factory, policy)
    finally:
        if not args.out:
            shutil.rmtree(out, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
