"""Collect scripted-expert demos for a suite into MCAP shards (both cameras, 7-D actions, proprio, instruction,
success): the env's demos (`envs.mjx_libero.collect`) written by the data side (`data.demo_shards`).

    python -m dynin_jax.recipes.collect_demos --suite libero_spatial --episodes 50 --out DIR

Episode i of a task starts from the task's stored initial state i (LIBERO's protocol; `--init random`: from a
fresh layout whose seed no stored state used, `init_states.demo_seed`), ends at the first
step whose goal holds (LIBERO's demos stop there) or at the suite's step limit. Writes one MCAP shard
per task under DIR/<suite>/ (see data/demo_shards.py) and DIR/<suite>/summary.json (success per task).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

from tqdm import tqdm

from dynin_jax.data import demo_shards
from dynin_jax.envs.mjx_libero.collect import Demo, collect_task
from dynin_jax.envs.mjx_libero.render import RENDERERS, check_size
from dynin_jax.envs.mjx_libero.tasks.init_states import MAX_DEMOS_PER_TASK
from dynin_jax.envs.mjx_libero.tasks.suites import select_tasks


def read_demos(path: str) -> list[Demo]:
    """The Demo records of one shard (.mcap) or .npz file this CLI (or `DemoWriter`) wrote."""
    return demo_shards.read_demos(path, Demo)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m dynin_jax.recipes.collect_demos", description=__doc__,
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
    with demo_shards.DemoWriter(args.out, args.suite, format=args.format) as writer, \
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
