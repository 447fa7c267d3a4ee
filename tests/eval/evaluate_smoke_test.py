"""End to end: the scripted expert in the real env through the CLI (one Spatial task, 2 episodes), a real
Policy restored from a tiny random checkpoint driving fake envs in two alternating groups, and process
workers."""

import importlib.util
import json
import os

import jax
import pytest

from dynin_jax.eval import EvalConfig, run_evaluation
from dynin_jax.eval.cli import main
from dynin_jax.eval.fakes import FakeEnvFactory, FakePolicy

ROOT = os.path.join(os.path.dirname(__file__), "..", "..")


def test_expert_cli_on_one_spatial_task(tmp_path, capsys):
    out = tmp_path / "expert"
    rc = main(["--env", "mjx_libero", "--policy", "expert", "--suites", "spatial", "--tasks", "0", "--episodes", "2",
               "--out", str(out), "--no-progress"])
    assert rc == 0
    brief = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert brief["per_suite"] == {"libero_spatial": 1.0} and brief["episodes"] == 2
    s = json.loads((out / "results.json").read_text())
    (row,) = s["per_task"]
    assert row["instruction"] == "pick up the black bowl between the plate and the ramekin and place it on the plate"
    assert row["successes"] == 2 and 50 < row["mean_steps"] < 220     # README: 121 steps on average
    task = json.loads((out / "tasks" / "libero_spatial__0.json").read_text())
    assert [e["init_id"] for e in task["episodes"]] == [0, 1] and task["max_steps"] == 220


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    from dynin_jax import model as model_lib
    from dynin_jax.data.samples import compute_action_stats
    from dynin_jax.data.synthetic import generate_dataset
    from dynin_jax.train import config as config_lib
    from dynin_jax.io.checkpoint import save_weights
    spec = importlib.util.spec_from_file_location("stage1_cfg_eval", os.path.join(ROOT, "configs", "stage1_oxe.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    d = mod.get_config("tiny,data=synthetic").to_dict()
    d["layout"]["instruction_len"] = 96          # LIBERO prompts are up to ~90 bytes
    cfg = config_lib.from_dict(d)
    mcfg = cfg.model_config()
    _, params = model_lib.init(mcfg, jax.random.key(0))
    stats = compute_action_stats(generate_dataset(0, 4, image_size=32, num_steps=8))
    path = save_weights(str(tmp_path_factory.mktemp("ckpt") / "checkpoints"), cfg, params, stats)
    return path, int(cfg.data.image_size), int(cfg.data.action_horizon)


def test_checkpoint_policy_goal_guided_two_groups(tmp_path, tiny_checkpoint):
    path, size, horizon = tiny_checkpoint
    cfg = EvalConfig(out=str(tmp_path / "p"), checkpoint=path, suites=("spatial",), tasks=(0, 1), episodes=2,
                     num_envs=4, envs_per_task=2, groups=2, composition="goal_guided", decode="bl35",
                     execute_steps=2, progress=False)
    s = run_evaluation(cfg, env_factory=FakeEnvFactory(max_steps=4))
    assert s["execute_steps"] == 2 and s["timing"]["policy_queries"] >= 4
    assert all(r["episodes"] == 2 for r in s["per_task"])
    lat = s["latency"]
    assert lat["query_ms"]["n"] >= 4 and 1 <= lat["evals_per_chunk"]["mean"] <= 35
    assert s["config"]["decode"] == "bl35"
    with pytest.raises(ValueError, match=r"--image-size 64 differs from the checkpoint's data.image_size"):
        run_evaluation(cfg.replace(image_size=64, out=str(tmp_path / "q")), env_factory=FakeEnvFactory())


def test_process_workers_match_threads(tmp_path):
    kw = dict(policy="checkpoint", suites=("spatial",), tasks=(0, 1), episodes=3, num_envs=2, envs_per_task=1,
              groups=2, progress=False)
    a = run_evaluation(EvalConfig(out=str(tmp_path / "t"), workers=1, **kw), env_factory=FakeEnvFactory(),
                       policy=FakePolicy())
    b = run_evaluation(EvalConfig(out=str(tmp_path / "p"), workers=1, worker_kind="process", **kw),
                       env_factory=FakeEnvFactory(), policy=FakePolicy())
    assert [r["successes"] for r in a["per_task"]] == [r["successes"] for r in b["per_task"]]
    assert [r["mean_steps"] for r in a["per_task"]] == [r["mean_steps"] for r in b["per_task"]]


@pytest.mark.slow
def test_checkpoint_policy_in_the_real_env(tmp_path, tiny_checkpoint):
    """Real renders (at the checkpoint's image size) through the policy and back into the env, with a video."""
    path, size, horizon = tiny_checkpoint
    cfg = EvalConfig(out=str(tmp_path / "real"), checkpoint=path, suites=("spatial",), tasks=(0,), episodes=1,
                     num_envs=1, composition="action_only", decode="bl35", videos=1, progress=False)
    s = run_evaluation(cfg)
    (row,) = s["per_task"]
    assert row["episodes"] == 1 and s["timing"]["policy_queries"] >= 220 // horizon
    assert len(row["videos"]) == 1 and os.path.exists(os.path.join(cfg.out, row["videos"][0]))
