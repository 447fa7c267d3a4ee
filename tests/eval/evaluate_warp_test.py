"""`--backend mjx --impl warp`: MJX-Warp physics with the MJX-Warp batch renderer drives a whole evaluation
(slot refill included: 3 episodes in 2 slots), and its recorded frames show the scene. Needs warp-lang
(GPU machines; CPU works, slowly), so it is slow-marked and skipped where warp is absent."""

import glob
import json

import numpy as np
import pytest

from dynin_jax.eval import EvalConfig, run_evaluation


def _warp():
    from dynin_jax.envs.mjx_libero.physics_mjx import warp_available
    return warp_available()


@pytest.mark.slow
@pytest.mark.skipif(not _warp(), reason="impl='warp' needs warp-lang (pip install 'mujoco-mjx[warp]')")
def test_expert_evaluation_on_mjx_warp_with_batch_renderer(tmp_path):
    import imageio.v2 as imageio
    cfg = EvalConfig(out=str(tmp_path / "w"), policy="expert", suites=("spatial",), tasks=(0,), episodes=3,
                     num_envs=2, envs_per_task=2, groups=1, backend="mjx", impl="warp", videos=1, progress=False)
    s = run_evaluation(cfg)
    (task,) = s["per_task"]
    assert (task["episodes"], task["successes"]) == (3, 3)  # the expert solves spatial/0 under MJX-Warp too
    (unit,) = [json.load(open(p)) for p in glob.glob(str(tmp_path / "w" / "tasks" / "*.json"))]
    assert [e["init_id"] for e in unit["episodes"]] == [0, 1, 2]
    assert 0 < s["env_utilisation"] <= 1
    (path,) = glob.glob(str(tmp_path / "w" / "videos" / "*" / "*.mp4"))
    frames = np.stack(imageio.mimread(path))
    assert frames.shape[1:] == (128, 128, 3)
    assert frames[0].std() > 10                              # a rendered scene, not a blank image
    assert np.abs(frames[-1].astype(int) - frames[0]).mean() > 1   # the arm moved between first and last frame
