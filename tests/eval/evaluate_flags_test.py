"""Bad flags give clear errors before any environment is built or policy queried; the CLI reports them."""

import os

import pytest

from dynin_jax.eval import EvalConfig, run_evaluation
from dynin_jax.eval.cli import main
from dynin_jax.eval.fakes import FakePolicy


class NoEnv:
    """An env factory that must never be called."""

    def __init__(self):
        self.calls = 0

    def __call__(self, *a, **k):
        self.calls += 1
        raise AssertionError("an environment was built before the flags were checked")


def base(tmp_path, **kw):
    d = dict(out=str(tmp_path / "o"), policy="expert", suites=("spatial",), episodes=2, progress=False)
    d.update(kw)
    return EvalConfig(**d)


@pytest.mark.parametrize("kw, match", [
    (dict(suites=("spatial", "bogus")), r"unknown suite 'bogus'.*available"),
    (dict(suites=("spatail",)), r"did you mean 'spatial'"),
    (dict(tasks=(0, 10)), r"task index 10 is outside suite libero_spatial"),
    (dict(episodes=51), r"--episodes must be in 1..50.*stored initial state"),
    (dict(episodes=0), r"--episodes must be in 1..50"),
    (dict(perturb="camrea=2"), r"unknown perturbation family 'camrea'"),
    (dict(perturb="camera=9"), r"camera.*level"),
    (dict(instructions=("direct", "sarcastic")), r"unknown track 'sarcastic'"),
    (dict(policy="greedy"), r"--policy must be one of"),
    (dict(composition="goal_guided"), r"--composition applies to a checkpoint policy"),
    (dict(policy="checkpoint"), r"give --checkpoint DIR"),
    (dict(num_envs=0), r"--num-envs must be >= 1"),
    (dict(envs_per_task=99, num_envs=10), r"--envs-per-task must be in 1..--num-envs"),
    (dict(worker_kind="fiber"), r"--worker-kind"),
    (dict(backend="mjx", worker_kind="process"), r"--worker-kind process runs C MuJoCo"),
    (dict(image_size=1000), r"image_size 1000x1000"),
    (dict(impl="taichi"), r"--impl must be 'jax' or 'warp'"),
    (dict(impl="warp"), r"--impl warp is an MJX implementation"),
    (dict(renderer="opengl"), r"--renderer must be 'auto', 'cpu' or 'warp'"),
    (dict(backend="mjx", impl="warp", renderer="cpu"), r"--renderer cpu needs --impl jax"),
])
def test_bad_flags_fail_before_rollout(tmp_path, kw, match):
    env = NoEnv()
    with pytest.raises(ValueError, match=match):
        run_evaluation(base(tmp_path, **kw), env_factory=env)
    assert env.calls == 0
    assert not os.path.exists(tmp_path / "o" / "tasks")


def test_default_env_factory_checks_warp_before_any_env(tmp_path, monkeypatch):
    import importlib.util

    from dynin_jax.eval import config as config_lib
    from dynin_jax.eval.runner import DefaultEnvFactory
    real = importlib.util.find_spec
    cfg = base(tmp_path, backend="mjx", impl="warp", perturb="light=1,noise=2")
    conds = config_lib.conditions(cfg)
    monkeypatch.setattr(importlib.util, "find_spec", lambda n, *a: None if n == "warp" else real(n, *a))
    with pytest.raises(ValueError, match=r"--impl warp / --renderer warp need warp-lang"):
        DefaultEnvFactory().check(cfg, conds)
    with pytest.raises(ValueError, match=r"need warp-lang"):   # C physics posed into the MJX-Warp renderer
        DefaultEnvFactory().check(cfg.replace(backend="c", impl="jax", renderer="warp"), conds)
    monkeypatch.setattr(importlib.util, "find_spec", lambda n, *a: object() if n == "warp" else real(n, *a))
    with pytest.raises(ValueError, match=r"families \['light'\] are applied by the CPU renderer only"):
        DefaultEnvFactory().check(cfg, conds)
    DefaultEnvFactory().check(cfg.replace(perturb="noise=2,robot=1"), config_lib.conditions(cfg.replace(perturb="noise=2,robot=1")))
    with pytest.raises(ValueError, match=r"families \['light'\] are applied by the CPU renderer only"):
        DefaultEnvFactory().check(cfg.replace(backend="c", impl="jax", renderer="warp"), conds)
    DefaultEnvFactory().check(cfg.replace(impl="jax"), conds)   # the CPU renderer shows every family


@pytest.mark.parametrize("kw, match", [
    (dict(composition="goal_guidd"), r"unknown inference composition 'goal_guidd'.*did you mean 'goal_guided'"),
    (dict(schedule="greedy"), r"--schedule must be one of"),
    (dict(schedule="controller"), r"--schedule controller needs --controller"),
    (dict(controller="c"), r"--controller is used by --schedule controller"),
    (dict(schedule="threshold", tau=1.5), r"--tau must be in \(0, 1\]"),
    (dict(decode="bl8"), r"--decode must be one of"),
    (dict(decode="bl7", block=7), r"--decode PRESET sets the whole action schedule"),
])
def test_bad_policy_flags(tmp_path, kw, match):
    env = NoEnv()
    cfg = base(tmp_path, policy="checkpoint", **kw)
    with pytest.raises(ValueError, match=match):
        run_evaluation(cfg, env_factory=env, policy=FakePolicy())
    assert env.calls == 0


def test_checkpoint_dir_missing_or_without_files(tmp_path):
    env = NoEnv()
    with pytest.raises(ValueError, match="no such directory"):
        run_evaluation(base(tmp_path, policy="checkpoint", checkpoint=str(tmp_path / "nope")), env_factory=env)
    empty = tmp_path / "ckpt"
    empty.mkdir()
    with pytest.raises(ValueError, match=r"--checkpoint .*ckpt.*no finalized checkpoint steps"):
        run_evaluation(base(tmp_path, policy="checkpoint", checkpoint=str(empty)), env_factory=env)
    step = empty / "7"                          # a step directory whose files are missing
    step.mkdir()
    with pytest.raises(ValueError, match=r"--checkpoint"):
        run_evaluation(base(tmp_path, policy="checkpoint", checkpoint=str(empty)), env_factory=env)
    assert env.calls == 0


def test_execute_steps_beyond_horizon(tmp_path):
    with pytest.raises(ValueError, match=r"--execute-steps=4 must be in 1..3"):
        run_evaluation(base(tmp_path, policy="checkpoint", execute_steps=4), env_factory=NoEnv(),
                       policy=FakePolicy(horizon=3))


def test_cli_prints_error_and_exits_2(tmp_path, capsys):
    rc = main(["--policy", "expert", "--suites", "spatial,nope", "--out", str(tmp_path / "c"), "--no-progress"],
              env_factory=NoEnv())
    assert rc == 2
    err = capsys.readouterr().err
    assert "evaluate.py: error: --suites: unknown suite 'nope'" in err
    assert main(["--checkpoint", "x", "--policy", "expert", "--out", str(tmp_path / "c")]) == 2
    assert "either --checkpoint or --policy" in capsys.readouterr().err
    assert main(["--policy", "random", "--tasks", "a,b", "--out", str(tmp_path / "c")]) == 2
    assert "--tasks: 'a' is not a valid int" in capsys.readouterr().err


class ShortTextPolicy(FakePolicy):
    def encode_instructions(self, texts, n):
        if any(len(t) > 40 for t in texts):
            raise ValueError("instruction 0: too many tokens > instruction_len 40")


def test_instruction_too_long_for_checkpoint(tmp_path):
    env = NoEnv()
    with pytest.raises(ValueError, match=r"libero_spatial/0 \(clean\): the instruction 'pick up the black bowl"):
        run_evaluation(base(tmp_path, policy="checkpoint"), env_factory=env, policy=ShortTextPolicy())
    assert env.calls == 0
