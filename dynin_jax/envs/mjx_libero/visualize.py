"""Look at it: a contact sheet of every task's first frame, and GIF/mp4 of expert episodes side by side.

    python -m dynin_jax.envs.mjx_libero.visualize sheet --out docs/images/mjx_libero_tasks.png
    python -m dynin_jax.envs.mjx_libero.visualize video --task libero_spatial/0 --num-envs 4 \
        --out docs/images/mjx_libero_expert.gif
Images use the upright camera view (what a person expects to see), not LIBERO's mirrored convention.
"""

from __future__ import annotations

import argparse
import os
import sys

import imageio.v2 as imageio
import jax
import numpy as np
from PIL import Image, ImageDraw

from .env import make
from .experts.expert import Expert
from .render import check_size
from .scene.assembly import CAMERAS
from .tasks.suites import get_task, suite_tasks


def _label(img: np.ndarray, text: str) -> np.ndarray:
    im = Image.fromarray(img)
    draw = ImageDraw.Draw(im)
    draw.rectangle([0, 0, im.width, 12], fill=(0, 0, 0))
    draw.text((2, 0), text, fill=(255, 255, 255))
    return np.asarray(im)


def contact_sheet(suites=("libero_spatial", "libero_object", "libero_goal", "libero_10"), size: int = 160,
                  cols: int = 5) -> np.ndarray:
    """uint8 image: agentview of init state 0 of every task, labelled '<suite> <index>'."""
    tiles = []
    for suite in suites:
        for task in suite_tasks(suite):
            env = make(task.full_name, num_envs=1, cameras=("agentview",), image_size=size,
                       image_convention="upright")
            state = env.reset(jax.random.key(0), init_ids=[0])
            img = env.render(state)["agentview_image"][0]
            tiles.append(_label(img, f"{suite.replace('libero_', '')} {task.index}"))
    while len(tiles) % cols:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.concatenate(tiles[i:i + cols], 1) for i in range(0, len(tiles), cols)]
    return np.concatenate(rows, 0)


def expert_frames(task: str, num_envs: int = 4, size: int = 128, every: int = 2, camera: str = "agentview"):
    """list of uint8[H, num_envs * W, 3]: the expert solving init states 0..num_envs-1 side by side."""
    env = make(task, num_envs=num_envs, cameras=(camera,), image_size=size, image_convention="upright")
    expert = Expert(env)
    state = env.reset(jax.random.split(jax.random.key(0), num_envs), init_ids=np.arange(num_envs))
    es = expert.reset(state)
    img = env.render(state)[f"{camera}_image"]
    frames = [np.concatenate(list(img), 1)]
    for t in range(env.max_steps):
        action, es = expert.act(state, es)
        state, obs, _, done, _ = env.step(state, action)
        if t % every == 0 or np.all(done):
            im = obs[f"{camera}_image"].copy()
            im[np.asarray(state.success), :4] = (0, 200, 0)      # green bar once an episode succeeded
            frames.append(np.concatenate(list(im), 1))
        if np.all(done):
            break
    return frames


def write_video(frames, path: str, fps: int = 10):
    if path.endswith(".gif"):
        ims = [Image.fromarray(f).quantize(colors=96, method=Image.Quantize.MEDIANCUT) for f in frames]
        ims[0].save(path, save_all=True, append_images=ims[1:], duration=int(1000 / fps), loop=0, optimize=True)
    else:
        imageio.mimwrite(path, frames, fps=fps)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m dynin_jax.envs.mjx_libero.visualize", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("sheet")
    s.add_argument("--out", required=True)
    s.add_argument("--size", type=int, default=160)
    v = sub.add_parser("video")
    v.add_argument("--task", default="libero_spatial/0")
    v.add_argument("--num-envs", type=int, default=4)
    v.add_argument("--size", type=int, default=128)
    v.add_argument("--every", type=int, default=2)
    v.add_argument("--camera", default="agentview", choices=CAMERAS)
    v.add_argument("--out", required=True, help=".gif (PIL) or .mp4 (imageio + ffmpeg)")
    args = ap.parse_args(argv)
    try:  # every flag, before the output directory is made
        checks = [("--size", check_size, args.size)]
        if args.cmd == "video":
            checks.append(("--task", get_task, args.task))
        for flag, check, value in checks:
            try:
                check(value)
            except ValueError as e:
                raise ValueError(f"{flag}: {e}") from None
        if args.cmd == "video":
            if args.num_envs < 1 or args.every < 1:
                raise ValueError(f"--num-envs and --every must be >= 1, got {args.num_envs} and {args.every}")
            if not args.out.endswith((".gif", ".mp4")):
                raise ValueError(f"--out {args.out}: expected a .gif or .mp4 file name")
    except ValueError as e:
        ap.error(str(e))
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    if args.cmd == "sheet":
        Image.fromarray(contact_sheet(size=args.size)).save(args.out, optimize=True)
    else:
        write_video(expert_frames(args.task, args.num_envs, args.size, args.every, args.camera), args.out)
    print(args.out, os.path.getsize(args.out), "bytes")
    return 0


if __name__ == "__main__":
    sys.exit(main())
