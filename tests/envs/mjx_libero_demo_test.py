"""Demo records: MCAP shard (and npz) round trip, and the collect CLI end to end."""

import json
import os

import numpy as np
import pytest

from dynin_jax.data import demo_shards as demo_writer
from dynin_jax.data.demo_shards import DemoWriter
from dynin_jax.envs.mjx_libero import render
from dynin_jax.envs.mjx_libero.collect import Demo
from dynin_jax.recipes import collect_demos as collect
from dynin_jax.recipes.collect_demos import read_demos


def _fake_demo(t=5, size=16, init_id=3, seed=0):
    rng = np.random.default_rng(seed)
    a = rng.uniform(-1, 1, (t, 7)).astype(np.float32)
    a[:, 6] = np.where(a[:, 6] > 0, 1.0, -1.0)
    return Demo(suite="libero_spatial", task="some_task", instruction="pick up the black bowl", init_id=init_id,
                success=True, agentview=rng.integers(0, 255, (t + 1, size, size, 3), dtype=np.uint8),
                wrist=rng.integers(0, 255, (t + 1, size, size, 3), dtype=np.uint8), actions=a,
                state=rng.normal(size=(t + 1, 8)).astype(np.float32), joint_pos=np.zeros((t + 1, 7), np.float32))


@pytest.mark.parametrize("fmt", ["mcap", "npz"])
def test_round_trip(tmp_path, fmt):
    demos = [_fake_demo(init_id=i, seed=i) for i in range(2)]
    with DemoWriter(str(tmp_path), "libero_spatial", format=fmt) as w:
        for d in demos:
            w.add(d)
    back = [d for p in w.paths for d in read_demos(p)]
    assert len(back) == 2
    for d, b in zip(demos, sorted(back, key=lambda x: x.init_id)):
        np.testing.assert_array_equal(b.agentview, d.agentview)
        np.testing.assert_array_equal(b.wrist, d.wrist)
        np.testing.assert_allclose(b.actions, d.actions, atol=1e-6)
        np.testing.assert_allclose(b.state, d.state, atol=1e-6)
        assert (b.instruction, b.init_id, b.success, b.task) == (d.instruction, d.init_id, True, d.task)


def test_shard_is_a_valid_pipeline_shard(tmp_path):
    from dynin_jax.data import mcap_shards
    d = _fake_demo()
    with DemoWriter(str(tmp_path), "libero_spatial") as w:
        w.add(d)
    counts = mcap_shards.verify_shard(w.paths[0])
    assert counts
    with mcap_shards.ShardReader(w.paths[0]) as r:
        ep = r.read_episode(0).to_episode(demo_writer._decode)
    # T+1 frames, T actions; gripper as absolute [0, 1] with 1 = open (LIBERO -1 = open)
    assert ep.images.shape[0] == d.actions.shape[0] + 1
    np.testing.assert_allclose(ep.actions[:, 6], (1 - d.actions[:, 6]) / 2)
    np.testing.assert_allclose(ep.actions[:, :6], d.actions[:, :6], atol=1e-6)


def test_demo_shape_errors():
    d = _fake_demo()
    with pytest.raises(ValueError, match="Demo.wrist has 5 rows for 5 actions"):
        Demo(**{**d.__dict__, "wrist": d.wrist[:-1]})


@pytest.mark.skipif(not render.gl_available(), reason="no offscreen OpenGL")
def test_collect_cli_writes_a_successful_demo(tmp_path, capsys):
    rc = collect.main(["--suite", "libero_spatial", "--tasks", "2", "--episodes", "1", "--num-envs", "1",
                       "--image-size", "32", "--out", str(tmp_path)])
    assert rc == 0
    summary = json.load(open(os.path.join(tmp_path, "libero_spatial", "summary.json")))
    (task,) = summary["tasks"].values()
    assert task == {"index": 2, "episodes": 1, "success": 1}
    paths = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["paths"]
    (demo,) = read_demos(paths[0])
    assert demo.success and demo.instruction == "pick up the black bowl from table center and place it on the plate"
    assert demo.agentview.shape[1:] == (32, 32, 3) and demo.agentview.shape[0] == demo.actions.shape[0] + 1
    assert demo.actions[-1, 6] == -1.0          # released: the gripper opens at the end


def _object_xy(env, qpos):
    """float[N, n_objects, 2]: the free objects' positions in a batch of qpos (what a layout places)."""
    adr = np.asarray(env.index.object_qpos)          # start of each free joint: x, y, z, quaternion
    return np.asarray(qpos)[:, adr[:, None] + np.arange(2)]


def test_random_demo_layouts_are_none_of_the_evaluation_states():
    """The protocol of the LIBERO recipe: demos from init='random' never start where an evaluation trial does."""
    import jax

    from dynin_jax.envs.mjx_libero import tasks
    from dynin_jax.envs.mjx_libero.tasks import init_states
    from dynin_jax.envs.mjx_libero.env import make
    stored_seeds = {init_states.task_seed(t) for s in tasks.SUITES for t in tasks.suite_tasks(s)}
    for suite in tasks.SUITES:
        for task in tasks.suite_tasks(suite)[:3]:
            seeds = [init_states.demo_seed(task, i) for i in range(6)]
            assert not stored_seeds & set(seeds) and len(set(seeds)) == 6
            env = make(task.full_name, num_envs=6, backend="c", init="random")
            state = env.reset(jax.numpy.stack([jax.random.key(s) for s in seeds]))
            demo_xy, eval_xy = _object_xy(env, state.ro.qpos), _object_xy(env, env.fixed_init_qpos)
            # every demo layout is more than 1 mm (max over objects) from every one of the 50 stored states
            gap = np.abs(demo_xy[:, None] - eval_xy[None]).max(axis=(2, 3))
            assert gap.min() > 1e-3, (task.full_name, gap.min())


@pytest.mark.skipif(not render.gl_available(), reason="no offscreen OpenGL")
def test_collect_records_each_random_demos_seed(tmp_path, capsys):
    import jax

    from dynin_jax.envs.mjx_libero import tasks
    from dynin_jax.envs.mjx_libero.tasks import init_states
    from dynin_jax.envs.mjx_libero.env import make
    rc = collect.main(["--suite", "libero_spatial", "--tasks", "2", "--episodes", "1", "--num-envs", "1",
                       "--image-size", "32", "--init", "random", "--out", str(tmp_path)])
    assert rc == 0
    paths = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["paths"]
    (demo,) = read_demos(paths[0])
    task = tasks.suite_tasks("libero_spatial")[2]
    assert (demo.init_id, demo.index, demo.seed) == (-1, 0, init_states.demo_seed(task, 0))
    env = make(task.full_name, num_envs=1, backend="c", init="random")
    first = env.observe(env.reset(jax.numpy.stack([jax.random.key(demo.seed)])), render_images=False)
    np.testing.assert_allclose(demo.state[0], first["state"][0], atol=1e-5)  # the seed names the layout
