"""`python evaluate.py --env mjx_libero (--checkpoint DIR | --policy expert|random) ...` (see --help)."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

from dynin_jax.envs.mjx_libero.render import RENDERERS
from dynin_jax.eval.config import NUM_INIT_STATES, EvalConfig, check_source, read_json_list
from dynin_jax.eval.runner import SetupError, run_evaluation
from dynin_jax.io.checkpoint import CheckpointError, read_meta_at

EXAMPLES = """examples:
  python evaluate.py --env mjx_libero --policy expert --suites spatial --episodes 10 --out runs/eval_expert
  python evaluate.py --env mjx_libero --checkpoint runs/libero_small/checkpoints --out runs/eval_small \\
      --composition goal_guided --schedule threshold --block 7 --tau 0.9 --num-envs 500 --envs-per-task 50 \\
      --workers 12 --worker-kind process --videos 2
  python evaluate.py ... --perturb camera=2,light=1        # one robustness condition per family
  python evaluate.py ... --instructions direct,commonsense,indirect   # ID / OOD instruction tracks
"""


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="evaluate.py", description="Batched LIBERO rollouts of a policy in mjx_libero: "
                                 "success tables (md/csv/json), query statistics, a bar plot and videos.",
                                 epilog=EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", default="mjx_libero", help="environment suite (only mjx_libero)")
    src = ap.add_argument_group("policy")
    src.add_argument("--checkpoint", help="training checkpoint directory (latest step) or one step directory")
    src.add_argument("--policy", choices=("expert", "random"), help="built-in policy instead of a checkpoint")
    src.add_argument("--source", help="which action statistics of the checkpoint (when it holds several)")
    src.add_argument("--composition", help="inference composition (action_only, goal_guided, joint, wm_filter, "
                                           "goal_guided_joint, goal_guided_wm_filter); default: goal_guided")
    src.add_argument("--decode", help="decode preset: base | bl1 | bl7 | bl35 (instead of --schedule/--block)")
    src.add_argument("--schedule", help="action decoding: base | threshold | cosine | controller")
    src.add_argument("--block", type=int, help="block length of the action schedule (1, 7, 35; 0 = whole chunk)")
    src.add_argument("--tau", type=float, help="commitment threshold of --schedule threshold (default 0.9)")
    src.add_argument("--controller", help="RL remasking controller checkpoint (--schedule controller)")
    src.add_argument("--execute-steps", type=int, help="actions executed per chunk before replanning "
                                                        "(default: the checkpoint's setting, else the whole chunk)")
    what = ap.add_argument_group("what to run")
    what.add_argument("--suites", help="comma list of spatial, object, goal, long (default: every suite there is)")
    what.add_argument("--tasks", help="comma list of task indices (every suite); default all")
    what.add_argument("--episodes", type=int, default=NUM_INIT_STATES,
                      help=f"episodes per task; episode i starts from stored state i (max {NUM_INIT_STATES})")
    what.add_argument("--perturb", help="LIBERO-Plus perturbations, e.g. camera=2,light=1 (levels 1..5)")
    what.add_argument("--perturb-mode", default="separate", choices=("separate", "combined"),
                      help="separate: one condition per family (robustness table); combined: all at once")
    what.add_argument("--clean", action="store_true", help="with --perturb, also run the unperturbed condition")
    what.add_argument("--instructions", help="instruction tracks: comma list of direct, commonsense, indirect")
    run = ap.add_argument_group("how to run")
    run.add_argument("--num-envs", type=int, default=50, help="environments in flight in total")
    run.add_argument("--envs-per-task", type=int, help="environments per concurrently running task "
                                                       "(default min(episodes, num_envs / 2))")
    run.add_argument("--groups", type=int, default=2, help="policy batches that alternate with env stepping")
    run.add_argument("--workers", type=int, default=1, help="env workers (threads or processes)")
    run.add_argument("--worker-kind", default="thread", choices=("thread", "process"))
    run.add_argument("--backend", default="c", choices=("c", "mjx"))
    run.add_argument("--impl", default="jax", choices=("jax", "warp"),
                     help="MJX implementation with --backend mjx; warp also renders with the MJX-Warp batch renderer")
    run.add_argument("--renderer", default="auto", choices=RENDERERS,
                     help="auto: CPU (OpenGL) renderer, MJX-Warp's with --impl warp; warp with --backend c: C MuJoCo "
                          "physics posed into the MJX-Warp renderer (GPU machines without OpenGL; process workers "
                          "share the GPU)")
    run.add_argument("--image-size", type=int, help="camera size (default: the checkpoint's; 128 otherwise)")
    run.add_argument("--seed", type=int, default=0)
    out = ap.add_argument_group("outputs")
    out.add_argument("--out", required=True, help="output directory (resumable: finished tasks are kept)")
    out.add_argument("--videos", type=int, default=0, help="mp4s of the first N successes and N failures per task")
    out.add_argument("--video-fps", type=int, default=20)
    out.add_argument("--overwrite", action="store_true", help="discard finished tasks in --out")
    out.add_argument("--no-progress", action="store_true")
    out.add_argument("--time-limit-s", type=float, default=0.0,
                     help="start no task after this many seconds (tasks in flight finish; rerun to resume); exit "
                          "code 3 while tasks are left")
    return ap


def config_from_args(args: argparse.Namespace) -> EvalConfig:
    if args.checkpoint and args.policy:
        raise ValueError("give either --checkpoint or --policy, not both")
    return EvalConfig(
        out=args.out, env=args.env, policy=args.policy or "checkpoint", checkpoint=args.checkpoint,
        source=args.source, suites=read_json_list(args.suites, "suites"), tasks=read_json_list(args.tasks, "tasks", int),
        episodes=args.episodes, composition=args.composition, decode=args.decode, schedule=args.schedule, block=args.block, tau=args.tau,
        controller=args.controller, execute_steps=args.execute_steps, perturb=args.perturb,
        perturb_mode=args.perturb_mode, clean=args.clean, instructions=read_json_list(args.instructions, "instructions"),
        num_envs=args.num_envs, envs_per_task=args.envs_per_task, groups=args.groups, workers=args.workers,
        worker_kind=args.worker_kind, backend=args.backend, impl=args.impl, renderer=args.renderer,
        image_size=args.image_size,
        videos=args.videos, video_fps=args.video_fps, seed=args.seed, overwrite=args.overwrite, progress=not args.no_progress,
        deadline_unix=time.time() + args.time_limit_s if args.time_limit_s > 0 else 0.0)


def checkpoint_sources(path: str) -> list[str] | None:
    """The action-statistics sources of a checkpoint directory's latest (or a step directory's) step; None
    when its meta cannot be read (loading the policy then reports why)."""
    if not os.path.isdir(path):
        return None
    try:
        return list(read_meta_at(path).get("action_stats") or {})
    except CheckpointError:
        return None


def main(argv=None, **run_kw) -> int:
    args = parser().parse_args(argv)
    try:
        cfg = config_from_args(args)
        if cfg.policy == "checkpoint" and cfg.checkpoint and run_kw.get("policy") is None:
            sources = checkpoint_sources(cfg.checkpoint)
            if sources is not None:
                check_source(cfg.source, sources, cfg.checkpoint)
    except ValueError as e:
        print(f"evaluate.py: error: {e}", file=sys.stderr)
        return 2
    try:
        summary = run_evaluation(cfg, **run_kw)
    except SetupError as e:
        print(f"evaluate.py: error: {e}", file=sys.stderr)
        return 2
    if summary.get("incomplete"):
        print(json.dumps(summary))
        return 3
    brief = {"macro_average": summary["macro_average"], "per_suite": summary["per_suite"],
             "episodes": summary["episodes"], "wall_s": round(summary["wall_s"], 1), "out": cfg.out}
    if summary.get("env_utilisation") is not None:
        brief["env_utilisation"] = round(summary["env_utilisation"], 3)
    for k in ("robustness", "instruction_tracks"):
        if k in summary:
            brief[k] = summary[k]
    print(json.dumps(brief))
    return 0
