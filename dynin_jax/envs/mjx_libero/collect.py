"""Collect scripted-expert demos for a suite (both cameras, 7-D actions, proprio, instruction, success).

    python -m dynin_jax.envs.mjx_libero.collect --suite libero_spatial --episodes 50 --out DIR

Episode i of a task starts from the task's stored initial state i (LIBERO's protocol; `--init random`: from a
fresh layout whose seed no stored state used, `init_states.demo_seed`), ends at the first
step whose goal holds (LIBERO's demos stop there) or at the suite's step limit. Writes one MCAP shard
per task under DIR/<suite>/ (see demo_writer.py) and DIR/<suite>/summary.json (success per task).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

from .init_states import MAX_DEMOS_PER_TASK
from .render import RENDERERS, check_size
from .tasks import canonical_suite, suite_tasks


def collect_task(task_name: str, episodes: int, *, num_envs: int, image_size: int, backend: str = "c",
                 impl: str = "jax", only_success: bool = False, progress=None, renderer: str = "auto",
                 init: str = "fixed"):
    """Yields Demo records of one task: init='fixed' starts demo i from stored state i (i < 50); init='random'
    from a fresh layout of the same placement regions, sampled from `init_states.demo_seed(task, i)` (no stored
    state's seed). backend='mjx' with impl='warp', or backend='c' with renderer='warp', render with the MJX-Warp
    batch renderer (GPU machines without OpenGL)."""
    import jax

    from .demo_writer import Demo
    from .env import make
    from .experts import Expert
    from .init_states import demo_seed
    if init not in ("fixed", "random"):
        raise ValueError(f"init={init!r}; expected 'fixed' (stored states) or 'random' (fresh layouts)")
    env = None
    for start in range(0, episodes, num_envs):
        ids = np.arange(start, min(start + num_envs, episodes))
        if env is None or env.num_envs != len(ids):
            kw = {"impl": impl} if backend == "mjx" else {}
            if renderer != "auto":
                kw["renderer"] = renderer
            env = make(task_name, num_envs=len(ids), backend=backend, init=init, **kw,
                       cameras=("agentview", "robot0_eye_in_hand"), image_size=image_size)
            expert = Expert(env)
        if init == "fixed":
            seeds = np.full(len(ids), -1)
            state = env.reset(jax.random.split(jax.random.key(0), len(ids)), init_ids=ids)
        else:
            seeds = np.asarray([demo_seed(env.task, int(i)) for i in ids])
            state = env.reset(jax.vmap(jax.random.key)(jax.numpy.asarray(seeds, jax.numpy.uint32)))
        es = expert.reset(state)
        obs = env.observe(state)
        frames, acts = [], []
        for _ in range(env.max_steps):
            action, es = expert.act(state, es)
            frames.append({k: np.asarray(obs[k]) for k in ("agentview_image", "robot0_eye_in_hand_image", "state",
                                                            "robot0_joint_pos")})
            acts.append(np.asarray(action))
            state, obs, _, done, _ = env.step(state, action)
            if np.all(np.asarray(done)):
                break
        frames.append({k: np.asarray(obs[k]) for k in frames[0]})
        t_end = np.asarray(state.t)
        success = np.asarray(state.success)
        for j, init_id in enumerate(ids):
            if progress is not None:
                progress.update(1)
            if only_success and not success[j]:
                continue
            T = int(t_end[j])
            yield Demo(suite=env.task.suite, task=env.task.name, instruction=env.instruction,
                       init_id=int(init_id) if init == "fixed" else -1, index=int(init_id), seed=int(seeds[j]),
                       success=bool(success[j]),
                       agentview=np.stack([f["agentview_image"][j] for f in frames[:T + 1]]),
                       wrist=np.stack([f["robot0_eye_in_hand_image"][j] for f in frames[:T + 1]]),
                       actions=np.stack([a[j] for a in acts[:T]]).astype(np.float32),
                       state=np.stack([f["state"][j] for f in frames[:T + 1]]).astype(np.float32),
                       joint_pos=np.stack([f["robot0_joint_pos"][j] for f in frames[:T + 1]]).astype(np.float32))


def select_tasks(suite: str, spec: str) -> tuple[str, list]:
    """(full suite name, its TaskSpecs chosen by `spec`: comma-separated indices, '' = all); ValueError naming
    --suite or --tasks (the CLIs' flags)."""
    try:
        suite = canonical_suite(suite)
    except ValueError as e:
        raise ValueError(f"--suite: {e}") from None
    tasks = suite_tasks(suite)
    parts = [p.strip() for p in spec.split(",") if p.strip()]
    bad = [p for p in parts if not (p.isdigit() and int(p) < len(tasks))]
    if bad:
        raise ValueError(f"--tasks: {bad[0]!r} is not a task index of {suite} (0..{len(tasks) - 1})")
    return suite, [tasks[int(p)] for p in parts] if parts else tasks


def main(argv=None) -> int:
    from tqdm import tqdm

    from .demo_writer import DemoWriter
    ap = argparse.ArgumentParser(prog="python -m dynin_jax.envs.mjx_libero.collect", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suite", required=True,
                    help="libero_spatial | libero_object | libero_goal | libero_10 (or spatial/object/goal/long)")
    ap.add_argument("--episodes", type=int, default=50, help="episodes per task (init states 0..N-1, at most 50)")
    ap.add_argument("--out", required=True, help="output directory")
    ap.add_argument("--tasks", default="", help="comma-separated task indices (default: all 10)")
    ap.add_argument("--num-envs", type=int, default=10, help="episodes simulated together")
    ap.add_argument("--image-size", type=int, default=128, help="128 or 256 (square)")
    ap.add_argument("--backend", default="c", choices=("c", "mjx"))
    ap.add_argument("--impl", default="jax", choices=("jax", "warp"),
                    help="MJX implementation with --backend mjx (warp: MJX-Warp physics and batch renderer)")
    ap.add_argument("--renderer", default="auto", choices=RENDERERS,
                    help="warp with --backend c: C physics posed into the MJX-Warp renderer (GPU without OpenGL)")
    ap.add_argument("--only-success", action="store_true", help="drop failed episodes")
    ap.add_argument("--init", default="fixed", choices=("fixed", "random"),
                    help="fixed: demo i from stored state i (LIBERO); random: fresh layouts from seeds no stored "
                         "state used (init_states.demo_seed), so evaluation on the stored states is on unseen ones")
    ap.add_argument("--format", default=None, choices=(None, "mcap", "npz"))
    args = ap.parse_args(argv)
    try:  # every flag, before the output directory is made
        most = 50 if args.init == "fixed" else MAX_DEMOS_PER_TASK
        if not 1 <= args.episodes <= most:
            raise ValueError(f"--episodes must be in 1..{most} with --init {args.init} (50 stored initial states per "
                             f"task; --init random takes more), got {args.episodes}")
        if args.num_envs < 1:
            raise ValueError(f"--num-envs must be >= 1, got {args.num_envs}")
        args.suite, tasks = select_tasks(args.suite, args.tasks)
        try:
            check_size(args.image_size)
        except ValueError as e:
            raise ValueError(f"--image-size: {e}") from None
        if args.impl == "warp" and args.backend != "mjx":
            raise ValueError("--impl warp is an MJX implementation: use it with --backend mjx")
        if args.renderer == "cpu" and args.impl == "warp":
            raise ValueError("--impl warp renders with the MJX-Warp renderer; --renderer cpu needs --impl jax")
    except ValueError as e:
        ap.error(str(e))
    summary = {}
    t0 = time.time()
    with DemoWriter(args.out, args.suite, format=args.format) as writer, \
            tqdm(total=args.episodes * len(tasks), unit="ep", desc=args.suite, file=sys.stderr) as bar:
        for task in tasks:
            ok = n = 0
            for demo in collect_task(task.full_name, args.episodes, num_envs=args.num_envs,
                                     image_size=args.image_size, backend=args.backend, impl=args.impl,
                                     only_success=args.only_success, progress=bar, renderer=args.renderer,
                                     init=args.init):
                writer.add(demo)
                ok += demo.success
                n += 1
            summary[task.name] = {"index": task.index, "episodes": n, "success": ok}
            bar.set_postfix_str(f"task {task.index}: {ok}/{n}")
    summary_path = os.path.join(args.out, args.suite, "summary.json")
    with open(summary_path, "w") as f:
        json.dump({"suite": args.suite, "seconds": round(time.time() - t0, 1), "tasks": summary}, f, indent=1)
    print(json.dumps({"suite": args.suite, "paths": writer.paths, "summary": summary_path}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
