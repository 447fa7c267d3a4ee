"""Render a frame set of the simulator scenes for the tokenizer trainer (`data.source='frames'`).

    python -m dynin_jax.recipes.sim_frames --suites libero_spatial,libero_object \
        --episodes 2 --every 4 --image-size 128 --out runs/frames128.npz

Frames are both cameras of scripted-expert episodes (init states 0..episodes-1 of every task), every
`every`-th step; `episode` numbers the episodes so the trainer holds out whole episodes. Written
atomically (temp file + rename) as a compressed .npz with `images` uint8[N, S, S, 3], `episode` int32[N].
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np
from tqdm import tqdm

from dynin_jax.envs.mjx_libero.collect import collect_task
from dynin_jax.envs.mjx_libero.render import check_size
from dynin_jax.envs.mjx_libero.tasks import canonical_suite, suite_tasks
from dynin_jax.io.files import atomic_path


def render_frames(suites, episodes: int, every: int, image_size: int, num_envs: int = 10, progress=None):
    images, episode, ep = [], [], 0
    for suite in suites:
        for task in suite_tasks(suite):
            for demo in collect_task(task.full_name, episodes, num_envs=min(num_envs, episodes),
                                     image_size=image_size, progress=progress):
                both = np.concatenate([demo.agentview[::every], demo.wrist[::every]])
                images.append(both)
                episode.append(np.full((len(both),), ep, np.int32))
                ep += 1
    return np.concatenate(images), np.concatenate(episode)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m dynin_jax.recipes.sim_frames", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suites", default="libero_spatial,libero_object")
    ap.add_argument("--episodes", type=int, default=2, help="episodes per task (>= 1; 10+ episodes overall "
                                                             "so that every 10th can be held out)")
    ap.add_argument("--every", type=int, default=4, help="keep every N-th step")
    ap.add_argument("--image-size", type=int, default=128)
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    try:  # every flag, before minutes of rendering
        suites = [canonical_suite(s) for s in args.suites.split(",") if s]
        if not suites:
            raise ValueError("names no suite")
    except ValueError as e:
        ap.error(f"--suites: {e}")
    if args.episodes < 1 or args.every < 1:
        ap.error("--episodes and --every must be >= 1")
    try:
        check_size(args.image_size)
    except ValueError as e:
        ap.error(f"--image-size: {e}")
    out_dir = os.path.dirname(os.path.abspath(args.out))
    if not os.path.isdir(out_dir):
        ap.error(f"--out {args.out}: directory {out_dir} does not exist")
    with tqdm(unit="ep", desc="render", file=sys.stderr) as bar:
        images, episode = render_frames(suites, args.episodes, args.every, args.image_size, progress=bar)
    with atomic_path(args.out, suffix=".npz") as tmp:  # np.savez names its file *.npz
        np.savez_compressed(tmp, images=images, episode=episode)
    print(json.dumps({"out": args.out, "frames": int(len(images)), "episodes": int(episode.max()) + 1,
                      "bytes": os.path.getsize(args.out)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
