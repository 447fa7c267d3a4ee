"""mp4 episodes (imageio + imageio-ffmpeg), the choice of which episodes get one, and reading them back.

Selection: the first N successes and the first N failures of a task in episode (initial-state) order.
"""

from __future__ import annotations

import warnings

import numpy as np

from dynin_jax.io.files import atomic_path

INSTALL_HINT = "pip install 'imageio>=2.31,<3' 'imageio-ffmpeg>=0.5,<0.7'"


def _ffmpeg_ok() -> bool:
    try:
        import imageio.v2  # noqa: F401
        import imageio_ffmpeg
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="os.fork")
            imageio_ffmpeg.get_ffmpeg_exe()
        return True
    except Exception:  # noqa: BLE001 - any import/binary failure means "no ffmpeg writer"
        return False


def _cv2_ok() -> bool:
    try:
        import cv2  # noqa: F401
        return True
    except Exception:  # noqa: BLE001
        return False


def writer() -> str | None:
    """'ffmpeg' (H.264 through imageio-ffmpeg), 'cv2' (MPEG-4 Part 2 through OpenCV, for images that ship
    OpenCV but no ffmpeg binary) or None."""
    return "ffmpeg" if _ffmpeg_ok() else "cv2" if _cv2_ok() else None


def check_writer() -> None:
    """Raises a ValueError naming the packages when mp4 writing is not possible here."""
    if writer() is None:
        raise ValueError(f"--videos needs an mp4 writer (imageio with the imageio-ffmpeg binary, or OpenCV); "
                         f"{INSTALL_HINT}")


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


def write_mp4(path: str, frames, fps: int = 20, kind: str | None = None) -> str:
    """frames: uint8[T, H, W, 3] (RGB). Written to a temporary name, then renamed (no half-written mp4s);
    kind: 'ffmpeg' | 'cv2' | None (whichever writer() finds)."""
    frames = np.asarray(frames)
    if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3 or len(frames) == 0:
        raise ValueError(f"video frames must be uint8[T, H, W, 3] with T >= 1, got {frames.dtype}{list(frames.shape)}")
    with atomic_path(path, suffix=".mp4") as tmp:  # the writers pick the container by extension
        if (kind or writer()) == "cv2":
            _write_cv2(tmp, frames, fps)
        else:
            import imageio.v2 as imageio
            with warnings.catch_warnings():  # ffmpeg runs by fork+exec: JAX's at-fork warning does not apply
                warnings.filterwarnings("ignore", message="os.fork")
                imageio.mimwrite(tmp, list(frames), fps=fps, codec="libx264", macro_block_size=1)
    return path


def _write_cv2(path: str, frames: np.ndarray, fps: int) -> None:
    import cv2
    h, w = frames.shape[1:3]
    out = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (w, h))
    if not out.isOpened():
        raise ValueError(f"OpenCV could not open an mp4v writer for {path}")
    try:
        for f in frames:
            out.write(np.ascontiguousarray(f[..., ::-1]))  # OpenCV takes BGR
    finally:
        out.release()


def read_video(path: str) -> np.ndarray:
    """uint8[T, H, W, 3] RGB frames of an mp4 (OpenCV, else imageio)."""
    try:
        import cv2
    except ImportError:
        import imageio.v3 as iio
        return np.asarray(iio.imread(path))
    cap = cv2.VideoCapture(path)
    frames = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        frames.append(frame[..., ::-1])
    cap.release()
    if not frames:
        raise ValueError(f"{path}: no frames could be read")
    return np.stack(frames)
