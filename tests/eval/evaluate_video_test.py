"""Videos: the first N successes and first N failures of each task (episode order, across refilled slots), one mp4 each,
holding the episode's frames from reset to its last step."""

import os
import warnings

import numpy as np
import pytest

from dynin_jax.eval import EvalConfig, run_evaluation
from dynin_jax.eval.fakes import FakeEnvFactory, FakePolicy
from dynin_jax.eval.video import select, write_mp4


def test_select_first_n_of_each_kind():
    outcomes = [(4, True), (0, False), (1, True), (2, True), (3, False), (5, False), (6, False)]
    assert select(outcomes, 2) == [(0, False), (1, True), (2, True), (3, False)]
    assert select(outcomes, 1, have_success=1) == [(0, False)]
    assert select(outcomes, 0) == []
    assert select([(1, True)], 3, have_failure=3) == [(1, True)]


def test_write_mp4_rejects_bad_frames(tmp_path):
    with pytest.raises(ValueError, match="uint8"):
        write_mp4(str(tmp_path / "a.mp4"), np.zeros((3, 16, 16, 3), np.float32))


def test_videos_follow_episode_order_across_refilled_slots(tmp_path):
    import imageio.v2 as imageio
    cfg = EvalConfig(out=str(tmp_path / "v"), policy="checkpoint", suites=("spatial",), tasks=(0, 1), episodes=8,
                     num_envs=6, envs_per_task=3, videos=2, progress=False)
    s = run_evaluation(cfg, env_factory=FakeEnvFactory(max_steps=9), policy=FakePolicy(horizon=2))
    for r in s["per_task"]:
        k = r["task"]
        ok = [(i + 2 * k) % 3 != 0 for i in range(8)]
        want_s = [i for i in range(8) if ok[i]][:2]
        want_f = [i for i in range(8) if not ok[i]][:2]
        want = sorted([f"videos/libero_spatial__{k}/ep{i:02d}_success.mp4" for i in want_s]
                      + [f"videos/libero_spatial__{k}/ep{i:02d}_failure.mp4" for i in want_f])
        assert r["videos"] == want
        for v in want:
            i = int(os.path.basename(v)[2:4])
            steps = 2 + i % 4 if ok[i] else 9
            with warnings.catch_warnings():
                warnings.filterwarnings("ignore", message="os.fork")      # ffmpeg is fork+exec'd
                frames = imageio.mimread(os.path.join(cfg.out, v))
            assert len(frames) == steps + 1
            assert frames[0].shape == (16, 16, 3)
    leftovers = [f for _, _, fs in os.walk(tmp_path / "v" / "videos") for f in fs if "partial" in f]
    assert leftovers == []


def test_cv2_writer_round_trip(tmp_path):
    """The OpenCV fallback (GPU images with OpenCV but no ffmpeg binary): frame count, size and colours
    (RGB order) survive, within MPEG-4 quantisation."""
    cv2 = pytest.importorskip("cv2")
    t = np.arange(6)
    frames = np.zeros((6, 32, 48, 3), np.uint8)
    frames[..., 0] = 200                       # red everywhere
    frames[:, :, :24, 2] = (40 * t)[:, None, None]  # blue ramps over time on the left half
    path = write_mp4(str(tmp_path / "c.mp4"), frames, fps=10, kind="cv2")
    cap = cv2.VideoCapture(path)
    got = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        got.append(f[..., ::-1])
    cap.release()
    got = np.stack(got).astype(float)
    assert got.shape == frames.shape
    assert abs(got[..., 0].mean() - 200) < 8
    left_blue = got[:, 4:28, 4:20, 2].mean(axis=(1, 2))
    np.testing.assert_allclose(left_blue, 40 * t, atol=12)
    assert not [f for f in os.listdir(tmp_path) if "partial" in f]
