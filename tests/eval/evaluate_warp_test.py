"""`--backend mjx --impl warp`: MJX-Warp physics with the MJX-Warp batch renderer drives a whole evaluation
(slot refill included: 3 episodes in 2 slots), and its recorded frames show the scene. Needs warp-lang
(GPU machines; CPU works, slowly), so it is slow-marked and skipped where warp is absent."""

import glob
import json

import numpy as np
import pytest

from dynin_jax.eval import EvalConfig, run_evaluation


def _warp():
    from dynin_jax.envs.mjx_libero.physics.mjx_backend import warp_available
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


@pytest.mark.slow
@pytest.mark.skipif(not _warp(), reason="impl='warp' needs warp-lang (pip install 'mujoco-mjx[warp]')")
def test_threaded_warp_demo_collection_matches_serial(tmp_path):
    """collect_many runs MJX tasks in threads (sim=warp recipe): the shards hold the same demos as a serial run."""
    from dynin_jax.recipes.collect_demos import read_demos
    from dynin_jax.recipes.demos import TaskJob, collect_many
    from dynin_jax.envs.mjx_libero import tasks as tasks_lib

    def jobs(root):
        return [TaskJob("libero_spatial", i, tasks_lib.get_task(f"libero_spatial/{i}").name, str(root), 2, 1, 2, 32,
                        "mjx", True, "warp") for i in (0, 1)]
    serial = collect_many(jobs(tmp_path / "s"), workers=1)
    threaded = collect_many(jobs(tmp_path / "t"), workers=2)
    assert [r["train"] for r in threaded] == [r["train"] for r in serial] == [1, 1]
    for a, b in zip(jobs(tmp_path / "s"), jobs(tmp_path / "t")):
        (da,), (db,) = read_demos(a.train_path), read_demos(b.train_path)
        assert da.instruction == db.instruction and da.init_id == db.init_id == 0
        np.testing.assert_allclose(da.actions, db.actions, atol=1e-5)
        np.testing.assert_array_equal(da.agentview, db.agentview)


@pytest.mark.slow
@pytest.mark.skipif(not _warp(), reason="impl='warp' needs warp-lang (pip install 'mujoco-mjx[warp]')")
def test_warp_lanes_in_two_thread_workers(tmp_path):
    """sim=warp evaluations deal MJX-Warp lanes to several thread workers: each task's episodes are all run once."""
    cfg = EvalConfig(out=str(tmp_path / "w2"), policy="expert", suites=("spatial",), tasks=(0, 1), episodes=2,
                     num_envs=4, envs_per_task=2, groups=1, workers=2, worker_kind="thread", backend="mjx",
                     impl="warp", progress=False)
    s = run_evaluation(cfg)
    assert sorted(t["task"] for t in s["per_task"]) == [0, 1]
    assert all((t["episodes"], t["successes"]) == (2, 2) for t in s["per_task"])


@pytest.mark.slow
@pytest.mark.skipif(not _warp(), reason="renderer='warp' needs warp-lang (pip install 'mujoco-mjx[warp]')")
def test_c_physics_in_process_workers_with_the_warp_renderer(tmp_path):
    """sim=hybrid: C MuJoCo lanes in two worker processes render with MJX-Warp (videos included)."""
    import imageio.v2 as imageio
    cfg = EvalConfig(out=str(tmp_path / "h"), policy="expert", suites=("spatial",), tasks=(0, 1), episodes=2,
                     num_envs=4, envs_per_task=2, groups=1, workers=2, worker_kind="process", backend="c",
                     renderer="warp", videos=1, progress=False)
    s = run_evaluation(cfg)
    assert all((t["episodes"], t["successes"]) == (2, 2) for t in s["per_task"])
    paths = sorted(glob.glob(str(tmp_path / "h" / "videos" / "*" / "*.mp4")))
    assert len(paths) == 2
    frames = np.stack(imageio.mimread(paths[0]))
    assert frames.shape[1:] == (128, 128, 3) and frames[0].std() > 10


@pytest.mark.slow
@pytest.mark.skipif(not _warp(), reason="renderer='warp' needs warp-lang (pip install 'mujoco-mjx[warp]')")
def test_hybrid_demo_collection_in_processes_matches_serial(tmp_path):
    from dynin_jax.envs.mjx_libero import tasks as tasks_lib
    from dynin_jax.recipes.collect_demos import read_demos
    from dynin_jax.recipes.demos import TaskJob, collect_many

    def jobs(root):
        return [TaskJob("libero_spatial", i, tasks_lib.get_task(f"libero_spatial/{i}").name, str(root), 2, 1, 2, 32,
                        "c", True, "jax", "warp") for i in (0, 1)]
    serial = collect_many(jobs(tmp_path / "s"), workers=1)
    procs = collect_many(jobs(tmp_path / "p"), workers=2)
    assert [r["train"] for r in procs] == [r["train"] for r in serial] == [1, 1]
    for a, b in zip(jobs(tmp_path / "s"), jobs(tmp_path / "p")):
        (da,), (db,) = read_demos(a.train_path), read_demos(b.train_path)
        np.testing.assert_array_equal(da.actions, db.actions)
        np.testing.assert_array_equal(da.agentview, db.agentview)
        assert da.agentview.shape[1:] == (32, 32, 3) and da.agentview[0].std() > 5
