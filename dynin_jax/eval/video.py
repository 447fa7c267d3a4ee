"""mp4 episodes (imageio + imageio-ffmpeg) and the choice of which episodes get one.

Selection: the first N successes and the first N failures of a task in episode (initial-state) order.
"""

from __future__ import annotations

import os
import warnings

import numpy as np

INSTALL_HINT = "pip install 'imageio>=2.31,<3' 'imageio-ffmpeg>=0.5,<0.7'"


def check_writer() -> None:
    """Raises a ValueError naming the packages when mp4 writing is not possible here."""
    try:
        import imageio.v2  # noqa: F401
        import imageio_ffmpeg
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="os.fork")
            imageio_ffmpeg.get_ffmpeg_exe()
    except Exception as e:  # noqa: BLE001 - any import/binary failure means "no writer"
        raise ValueError(f"--videos needs an mp4 writer (imageio with the imageio-ffmpeg binary): {e}; "
                         f"{INSTALL_HINT}") from e


def select(outcomes, n: int, have_success: int = 0, have_failure: int = 0) -> list[tuple[int, bool]]:
    """outcomes: (episode id, success) pairs; the first (n - have_*) of each kind in id order."""
    out, ns, nf = [], have_success, have_failure
    for ep, ok in sorted((int(e), bool(s)) for e, s in outcomes):
        if ok and ns < n:
            out.append((ep, True))
            ns += 1
        elif not ok and nf < n:
            out.append((ep, False))
            nf += 1
    return out


def video_name(episode: int, success: bool) -> str:
    return f"ep{episode:02d}_{'success' if success else 'failure'}.mp4"


def write_mp4(path: str, frames, fps: int = 20) -> str:
    """frames: uint8[T, H, W, 3]. Written to a temporary name, then renamed (no half-written mp4s)."""
    import imageio.v2 as imageio
    frames = np.asarray(frames)
    if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3 or len(frames) == 0:
        raise ValueError(f"video frames must be uint8[T, H, W, 3] with T >= 1, got {frames.dtype}{list(frames.shape)}")
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    tmp = path[:-4] + ".partial.mp4"
    with warnings.catch_warnings():  # ffmpeg runs by fork+exec: JAX's at-fork warning does not apply
        warnings.filterwarnings("ignore", message="os.fork")
        imageio.mimwrite(tmp, list(frames), fps=fps, codec="libx264", macro_block_size=1)
    os.replace(tmp, path)
    return path
