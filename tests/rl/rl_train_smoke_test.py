"""The PPO run end to end on a tiny random-weight policy and one 32 px env: metrics rows, Orbax
checkpoints that Policy.load(..., controller=load_controller(DIR)) reads, resume; the train.py CLI run is marked slow."""

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from dynin_jax.inference.policy import Policy
from dynin_jax.inference import controller as ctl
from dynin_jax.rl import config as rl_config
from dynin_jax.rl.rollout import RewardConfig, collect_episodes
from dynin_jax.rl.train import build_policy, controller_config, policy_meta, run

from rl_helpers import ROOT, load_config_module, write_policy_checkpoint

TEXT_KEYS = ("return", "env_return", "success", "evals_per_chunk", "approx_kl", "clip_frac", "entropy",
             "value_loss", "decisions_per_s", "explained_variance")


def tiny_cfg(**run_kw):
    d = load_config_module("rl_remask").get_config("tiny").to_dict()
    d["env"].update(num_envs=1, max_chunks=2)
    d["run"].update(progress=False, **run_kw)
    return d


def test_run_writes_metrics_checkpoints_and_resumes(tmp_path):
    ckpt = write_policy_checkpoint(str(tmp_path / "policy"))
    work = str(tmp_path / "rl")
    last = run(tiny_cfg(iterations=2, save_every=1), work, policy_checkpoint=ckpt)
    assert last["step"] == 2
    rows = [json.loads(x) for x in open(os.path.join(work, "metrics.jsonl"))]
    assert [r["step"] for r in rows] == [1, 2]
    for r in rows:
        assert all(k in r and np.isfinite(r[k]) for k in TEXT_KEYS if k != "explained_variance"), r
        assert 1 <= r["evals_per_chunk"] <= 35 and r["success"] in (0.0, 1.0)
        # no env reward from a random policy in 10 steps: the return is exactly the evaluation cost
        np.testing.assert_allclose(r["return"], -0.01 * r["evals_per_chunk"] * r["chunks"], rtol=1e-4)
    assert sorted(os.listdir(os.path.join(work, "checkpoints"))) == ["1", "2"]
    c = ctl.load_controller(os.path.join(work, "checkpoints"))
    assert c.meta["step"] == 2 and c.config.hidden_dim == 128 and c.greedy
    p = Policy.load(ckpt, composition="action_only", controller=ctl.load_controller(os.path.join(work, "checkpoints")))
    p.act(np.zeros((1, 32, 32, 3), np.uint8), "put the bowl on the plate")
    assert 1 <= p.last_metrics["evals_per_chunk"] <= 35
    # resume: one more iteration from checkpoint 2
    last = run(tiny_cfg(iterations=3, save_every=1), work, policy_checkpoint=ckpt)
    assert last["step"] == 3
    assert [json.loads(x)["step"] for x in open(os.path.join(work, "metrics.jsonl"))] == [1, 2, 3]


def test_config_variants_and_errors():
    mod = load_config_module("rl_remask")
    c = mod.get_config("policy=/x/ckpt,suite=goal,envs=4,eta_den=0.02").to_dict()
    cfg = rl_config.from_dict(c)
    assert cfg.policy.checkpoint == "/x/ckpt" and cfg.env.num_envs == 4 and cfg.reward.eta_den == 0.02
    assert cfg.env.tasks == tuple(f"libero_goal/{i}" for i in range(10))
    with pytest.raises(ValueError, match="did you mean ppo.clip_eps"):
        rl_config.from_dict({**c, "ppo": {**c["ppo"], "clip_epsilon": 0.1}})
    with pytest.raises(ValueError, match="unknown config variant"):
        mod.get_config("tinyy")
    with pytest.raises(ValueError, match="policy.checkpoint is empty"):
        run(mod.get_config("").to_dict(), "/tmp/never_used_rl_dir")


class FakeEnv:
    """Two envs: env 0 earns reward 1 at its 3rd step and is done; env 1 never finishes."""

    num_envs, instruction, max_steps = 2, "put the bowl on the plate", 100

    class State:
        def __init__(self, t, done, success):
            self.t, self.done, self.success = t, done, success

    def reset(self, keys, init_ids=None):
        return self.State(np.zeros(2, int), np.zeros(2, bool), np.zeros(2, bool))

    def observe(self, state):
        return {"agentview_image": np.full((2, 32, 32, 3), 100, np.uint8)}

    def step(self, state, actions):
        assert actions.shape == (2, 7)
        t = state.t + ~state.done
        hit = (t == 3) & ~state.done
        hit[1] = False
        s = self.State(t, state.done | hit, state.success | hit)
        return s, self.observe(s), hit.astype(np.float32), s.done, {}


def test_rollout_rewards_discounts_and_episode_ends(tmp_path):
    ckpt = write_policy_checkpoint(str(tmp_path / "policy"))
    cfg = rl_config.from_dict(tiny_cfg())
    ccfg = controller_config(cfg, policy_meta(ckpt))
    policy = build_policy(cfg, ckpt, ctl.Controller(ccfg, ctl.init_params(ccfg, jax.random.key(0)), greedy=False,
                                                    trace=True))
    reward = RewardConfig(eta_den=0.1, eta_step=0.5, gamma=0.9)
    tr, stats = collect_episodes(policy, FakeEnv(), jax.random.key(0), reward=reward, max_chunks=2)
    np.testing.assert_array_equal(stats["chunks"], [1, 2])
    np.testing.assert_array_equal(stats["env_return"], [1.0, 0.0])
    np.testing.assert_array_equal(stats["success"], [True, False])
    assert stats["env_steps"] == 5 + 5 + 5 - 2      # env 0 stops counting after its 3rd step
    for e, n_chunks, r_env in ((0, 1, 1.0), (1, 2, 0.0)):
        rows = np.flatnonzero(tr.env == e)
        assert np.all(np.diff(rows) == 1)             # env-major, contiguous
        ends = rows[tr.chunk_end[rows]]
        assert len(ends) == n_chunks and ends[-1] == rows[-1]
        np.testing.assert_allclose(tr.reward[ends], r_env * (np.arange(n_chunks) == 0) - 0.5 - 0.1, rtol=1e-6)
        inner = rows[~tr.chunk_end[rows]]
        np.testing.assert_allclose(tr.reward[inner], -0.1)
        np.testing.assert_allclose(tr.discount[ends], 0.9)
        np.testing.assert_allclose(tr.discount[inner], 1.0)
        np.testing.assert_array_equal(tr.done[rows], np.arange(len(rows)) == len(rows) - 1)
        assert np.all(tr.masked[rows][tr.count[rows] >= 0].any(-1))
    assert stats["decisions"] == len(tr) and tr.features.shape[1:] == (35, 128 + 4)
    np.testing.assert_allclose(stats["evals_per_chunk"], len(tr) / 3)


@pytest.mark.slow
def test_train_cli_tiny(tmp_path):
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    out = subprocess.run([sys.executable, os.path.join(ROOT, "train.py"), "--config",
                          os.path.join(ROOT, "configs", "rl_remask.py") + ":tiny", "--workdir", str(tmp_path)],
                         capture_output=True, text=True, env=env, cwd=ROOT, timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]
    rows = [json.loads(x) for x in open(tmp_path / "metrics.jsonl")]
    assert len(rows) == 4 and os.path.isdir(tmp_path / "checkpoints" / "4")
    assert os.path.isdir(tmp_path / "policy" / "checkpoints" / "20")


def test_a_trained_controller_round_trips_through_evaluate(tmp_path, capsys):
    """The controller PPO saved, loaded by evaluate.py's --schedule controller --controller DIR path, decodes the
    tokens the in-memory controller of the training run decodes; and evaluate.py runs an episode with it."""
    from dynin_jax.eval import EvalConfig
    from dynin_jax.eval.cli import main as evaluate_main
    from dynin_jax.eval.policies import load_policy
    ckpt = write_policy_checkpoint(str(tmp_path / "policy"))
    work = str(tmp_path / "rl")
    saved = {}
    run(tiny_cfg(iterations=2, save_every=2), work, policy_checkpoint=ckpt,
        on_save=lambda it, params: saved.setdefault(it, jax.tree.map(np.asarray, params)))
    cdir = os.path.join(work, "checkpoints")
    c = ctl.load_controller(cdir)
    in_memory = Policy.load(ckpt, composition="action_only",
                            controller=ctl.Controller(c.config, saved[2], greedy=True))
    loaded = load_policy(EvalConfig(out=str(tmp_path / "e"), checkpoint=ckpt, composition="action_only",
                                    schedule="controller", controller=cdir))
    images = np.random.default_rng(0).integers(0, 255, (3, 32, 32, 3), dtype=np.uint8)
    text = ["put the bowl on the plate", "open the drawer", "turn on the stove"]
    key = jax.random.key(7)
    a, b = in_memory.act(images, text, key=key), loaded.act(images, text, key=key)
    np.testing.assert_array_equal(np.asarray(in_memory.last_output.action_tokens),
                                  np.asarray(loaded.last_output.action_tokens))
    np.testing.assert_array_equal(a, b)
    assert in_memory.last_metrics["evals_per_chunk"] == loaded.last_metrics["evals_per_chunk"]
    rc = evaluate_main(["--env", "mjx_libero", "--checkpoint", ckpt, "--composition", "action_only",
                        "--schedule", "controller", "--controller", cdir, "--suites", "spatial", "--tasks", "0",
                        "--episodes", "1", "--num-envs", "1", "--videos", "0", "--out", str(tmp_path / "eval")])
    assert rc == 0
    res = json.load(open(tmp_path / "eval" / "results.json"))
    assert res["episodes"] == 1 and 1 <= res["latency"]["evals_per_chunk"]["mean"] <= 35
