"""Every CLI error is one line (issue 30, part 4): each hostile input, through the real entry point in this process,
gives exit status 2, a single `prog: error: ...` line naming the flag or field and what was expected (with a
did-you-mean for a misspelt name), no traceback, and leaves nothing behind (no run directory, no checkpoint, no
collect output)."""

import importlib.util
import json
import os

import jax
import pytest

import train
from dynin_jax import model as model_lib
from dynin_jax.convert import to_torch
from dynin_jax.data.samples import compute_action_stats
from dynin_jax.data.synthetic import generate_dataset
from dynin_jax.envs.mjx_libero import experts, visualize
from dynin_jax.envs.mjx_libero import generate_init_states as init_states
from dynin_jax.eval import cli as eval_cli
from dynin_jax.io import checkpoint
from dynin_jax.io.checkpoint import save_weights
from dynin_jax.io.config import (ConfigError, check_range, check_type, load_config_file, parse_variants,
                                 set_override)
from dynin_jax.recipes import collect_demos as collect
from dynin_jax.recipes import libero, sim_frames, stage_evaluate
from dynin_jax.recipes.checks import PipelineSection, check_recipe_config
from dynin_jax.rl import config as rl_config
from dynin_jax.train import config as config_lib
from dynin_jax.train.data_feed import PIPELINE_DEFAULTS

ROOT = os.path.join(os.path.dirname(__file__), "..")
STAGE1, TOKENIZER, RL, LIBERO = (os.path.join(ROOT, "configs", f) for f in
                                 ("stage1_oxe.py", "tokenizer_mjx.py", "rl_remask.py", "libero_small.py"))
RECIPE = "python -m dynin_jax.recipes.libero"


def run_cli(capsys, fn, *args):
    """(exit status, stderr) of fn(*args); a SystemExit is the status."""
    try:
        rc = fn(*args)
    except SystemExit as e:
        rc = e.code
    return rc, capsys.readouterr().err


def assert_one_error(rc, err, prog, *fragments):
    """rc 2, exactly one `prog: error:` line holding every fragment, no traceback; other stderr lines may only be
    argparse's usage lines."""
    assert rc == 2, err
    assert "Traceback" not in err, err
    errors = [line for line in err.splitlines() if line.startswith(f"{prog}: error: ")]
    assert len(errors) == 1, err
    rest = [line for line in err.splitlines() if line.strip() and line not in errors]
    assert all(line.startswith("usage:") or line.startswith(" ") for line in rest), err
    for f in fragments:
        assert f in errors[0], (f, errors[0])
    return errors[0]


# ---- train.py -------------------------------------------------------------------------------------------
def train_cli(*argv):
    return train.main(train.parse_flags(["train.py", *argv]))


@pytest.mark.parametrize("config, flags, fragments", [
    ("stage1_oxe.py:tinyy", [], ["--config", "unknown config variant 'tinyy'", "did you mean 'tiny'"]),
    ("stage1_oxe.py:tiny", ["--config.optim.peak_lrr=1e-3"],
     ["--config.optim.peak_lrr=1e-3", "unknown key 'optim.peak_lrr'", "did you mean 'optim.peak_lr'"]),
    ("stage1_oxe.py:tiny", ["--config.model.preset=huge"], ["model.preset='huge'; expected 'tiny', ", "'8b'"]),
    ("stage1_oxe.py:tiny", ["--config.model.preset=smal"], ["model.preset='smal'", "did you mean 'small'"]),
    ("stage1_oxe.py:tiny,data=synthetic", ["--config.run.max_steps=-5"], ["run.max_steps=-5 must be >= 1"]),
    ("stage1_oxe.py:tiny", ["--config.run.max_steps", "-5"], ["run.max_steps=-5 must be >= 1"]),
    ("stage1_oxe.py:tiny", ["--config.optim.peak_lr=abc"],
     ["--config.optim.peak_lr=abc", "optim.peak_lr must be a number"]),
    ("stage1_oxe.py:tiny", ["--config.optim.peak_lr=0"], ["optim.peak_lr=0.0 must be > 0"]),
    ("stage1_oxe.py:tiny", ["--config.optim.b2=1.5"], ["optim.b2=1.5 must be in [0, 1)"]),
    ("stage1_oxe.py:tiny", ["--config.run.max_steps=1.5"], ["run.max_steps must be an int, got '1.5'"]),
    ("stage1_oxe.py:tiny", ["--config.data.batch_size=0"], ["data.batch_size=0 must be >= 1"]),
    ("stage1_oxe.py:tiny", ["--config.objectives.bin_mae_beta=-1"], ["objectives.bin_mae_beta=-1.0 must be >= 0"]),
    ("stage1_oxe.py:tiny", ["--config.objectives.mask_eps=0"], ["objectives.mask_eps=0.0 must be in (0, 1)"]),
    ("stage1_oxe.py:tiny", ['--config.objectives.exposure={"po": 0, "wm": 0}'], ["objectives.exposure=", "ratio > 0"]),
    ("stage1_oxe.py:tiny", ["--config.objectives.exposure.pp=1"], ["unknown key 'objectives.exposure.pp'",
                                                                "did you mean 'objectives.exposure.po'"]),
    ("stage1_oxe.py:tiny", ["--config.tokens.space=tyni"], ["tokens.space='tyni'", "did you mean 'tiny'"]),
    ("stage1_oxe.py:tiny", ["--config.model.remat_policy=minimal_with_atention"],
     ["model.remat_policy='minimal_with_atention'", "did you mean 'minimal_with_attention'"]),
    ("stage1_oxe.py:tiny", ["--config.run.progress=maybe"], ["run.progress must be a bool"]),
    ("stage1_oxe.py:tiny", ["--config.run.resume_from=latest_vaild"],
     ["run.resume_from='latest_vaild' must be one of ['latest', 'latest_valid']", "did you mean 'latest_valid'"]),
    ("stage1_oxe.py:tiny", ["--config.mesh.data=0"], ["mesh.data=0 must be positive, or -1"]),
    ("stage1_oxe.py:tiny", ["--config.run.init_weights_from=/nonexistent/ckpt"],
     ["run.init_weights_from='/nonexistent/ckpt'"]),
    ("stage1_oxe.py", [], ["data.text_tokenizer='data/llada_tokenizer/tokenizer.json': no such file"]),
    ("stage1_oxe.py:segment=3", [], ["variant segment=3; expected 1 or 2"]),
    ("stage1_oxe.py:tiny,data=mcapp", [], ["variant data='mcapp'", "did you mean 'mcap'"]),
    ("nope.py", [], ["no such config file", "nope.py"]),
    ("stage1_oxe.py:tiny", ["--workdirr=x"], ["Unknown command line flag 'workdirr'", "workdir"]),
    ("stage1_oxe.py:tiny", ["--config.run.max_steps"], ["--config.run.max_steps: expected a value"]),
    ("tokenizer_mjx.py:tiny", ["--config.data.source=scene"], ["data.source='scene'", "did you mean 'scenes'"]),
    ("tokenizer_mjx.py:tiny", ["--config.optim.peak_lr=-1"], ["optim.peak_lr=-1.0 must be > 0"]),
    ("tokenizer_mjx.py:steps=abc", [], ["config variant steps='abc' must be an int"]),
    ("rl_remask.py:tiny", ["--config.env.tasks=libero_spatail/0"], ["env.tasks[0]", "did you mean 'libero_spatial'"]),
    ("rl_remask.py:tiny", ["--config.ppo.lr=0"], ["ppo.lr=0.0 must be > 0"]),
    ("rl_remask.py:tiny", ["--config.env.camera=agentviw"], ["env.camera='agentviw'", "did you mean 'agentview'"]),
    ("rl_remask.py:tiny", ["--config.run.iterations=0"], ["run.iterations=0 must be >= 1"]),
    ("rl_remask.py:tiny", ["--config.policy.train.run.max_steps=0"], ["policy.train: run.max_steps=0 must be >= 1"]),
    ("rl_remask.py:policy=/nonexistent/ckpt", [],
     ["policy.checkpoint='/nonexistent/ckpt': no such checkpoint directory"]),
    ("libero_small.py:tiny", [], ["is a LIBERO recipe config", "python -m dynin_jax.recipes.libero"]),
])
def test_train_cli_errors_are_one_line_and_write_nothing(tmp_path, capsys, config, flags, fragments):
    workdir = tmp_path / "run"
    rc, err = run_cli(capsys, train_cli, "--config", os.path.join(ROOT, "configs", config), *flags,
                      "--workdir", str(workdir))
    assert_one_error(rc, err, "train.py", *fragments)
    assert not workdir.exists()  # no run directory, checkpoint or on-the-fly RL policy


def test_train_batch_not_divisible_over_the_mesh(tmp_path, capsys):
    n = jax.device_count()
    if n < 2:
        pytest.skip("needs several (fake) devices")
    rc, err = run_cli(capsys, train_cli, "--config", STAGE1 + ":tiny,data=synthetic",
                      f"--config.data.batch_size={n + 1}", "--workdir", str(tmp_path / "run"))
    assert_one_error(rc, err, "train.py", f"data.batch_size={n + 1} must be divisible by the mesh's data*fsdp={n}")
    assert not (tmp_path / "run").exists()


def test_train_overrides_keep_their_types(tmp_path):
    cfg = train.parse_flags(["train.py", "--config", STAGE1 + ":tiny", "--config.optim.peak_lr=1e-4",
                             "--config.run.max_steps", "7", "--config.run.progress=false",
                             "--config.objectives.lambdas.wm=0.5", "--workdir", str(tmp_path)])
    tc = config_lib.from_dict(cfg)
    assert (tc.optim.peak_lr, tc.run.max_steps, tc.run.progress, tc.objectives.lambdas["wm"]) == (1e-4, 7, False, 0.5)


def test_resume_modes_match_the_checkpointer():
    assert config_lib.RESUME_MODES == checkpoint.RESUME_MODES


# ---- the LIBERO recipe -----------------------------------------------------------------------------------
@pytest.mark.parametrize("extra, fragments", [
    (["--set", "train.optim.peak_lr=abc"], ["--set train.optim.peak_lr=abc", "train.optim.peak_lr must be a number"]),
    (["--set", "train.optim.peak_lrr=1"], ["unknown key 'train.optim.peak_lrr'", "did you mean 'train.optim.peak_lr'"]),
    (["--set", "train.optim"], ["--set train.optim: expected SECTION.KEY=VALUE"]),
    (["--set", "train.optim.peak_lr.x=1"], ["train.optim.peak_lr is a value, not a config section"]),
    (["--set", "train.run.max_steps=-5"], ["train: run.max_steps=-5 must be >= 1"]),
    (["--set", "collect.episodes_per_task=1001"], ["collect.episodes_per_task=1001 must be in [1, 1000]"]),
    (["--set", "collect.heldout_per_task=3"],
     ["collect.heldout_per_task=3 must be in [0, collect.episodes_per_task=3)"]),
    (["--set", "collect.tasks=0,42"], ["collect.tasks: index 42 is outside libero_spatial's 10 tasks"]),
    (["--set", "collect.backend=mjc"], ["collect.backend='mjc'", "did you mean 'mjx'"]),
    (["--set", "suites=spatail"], ["suites='spatail'", "did you mean 'spatial'"]),
    (["--set", "tokenizer.kind=color"], ["tokenizer.kind='color'", "did you mean 'color_grid'"]),
    (["--set", "tokenizer.config.optim.peak_lr=0"], ["tokenizer.config: optim.peak_lr=0.0 must be > 0"]),
    (["--set", "train.layout.image_tokens=64"], ["train.layout.image_tokens=64", "gives 16 tokens per frame"]),
    (["--set", "pipeline.num_groups=0"], ["pipeline.num_groups=0 must be >= 1"]),
    (["--set", "evaluate.episodes=51"], ["evaluate.settings[0]", "--episodes must be in 1..50"]),
    (["--set", "evaluate.settings.0.composition=goal_guidd"], ["evaluate.settings[0]", "did you mean 'goal_guided'"]),
    (["--set", "evaluate.offline.decodes=[\"bl8\"]"], ["evaluate.offline.decodes[0]='bl8'"]),
    (["--stages", "colect"], ["--stages='colect'", "did you mean 'collect'"]),
    (["--restart", "trian"], ["--restart='trian'", "did you mean 'train'"]),
    (["--time-limit-s", "-1"], ["--time-limit-s -1.0 must be >= 0"]),
])
def test_recipe_errors_are_one_line_before_any_stage(tmp_path, capsys, extra, fragments):
    workdir = tmp_path / "recipe"
    rc, err = run_cli(capsys, libero.main, ["--config", LIBERO + ":tiny", "--workdir", str(workdir), *extra])
    assert_one_error(rc, err, RECIPE, *fragments)
    assert not workdir.exists()  # Recipe() makes the workdir: no stage (collect included) started


def test_recipe_bad_variant(tmp_path, capsys):
    rc, err = run_cli(capsys, libero.main, ["--config", LIBERO + ":tiny,sim=wrap", "--workdir", str(tmp_path / "r")])
    assert_one_error(rc, err, RECIPE, "variant sim='wrap'", "did you mean 'warp'")
    assert not (tmp_path / "r").exists()


class StubRecipe(libero.Recipe):
    """Every stage writes one file instead of its work."""

    def _stage(self, name):
        os.makedirs(os.path.join(self.root, name), exist_ok=True)
        path = os.path.join(self.root, name, "out.txt")
        with open(path, "w") as f:
            f.write(name)
        return True, {}, [path]

    def stage_collect(self):
        return self._stage("collect")

    def stage_tokenizer(self):
        return self._stage("tokenizer")

    def stage_train(self):
        return self._stage("train")


def test_recipe_workdir_conflict_is_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(libero, "Recipe", StubRecipe)
    argv = ["--config", LIBERO + ":tiny", "--workdir", str(tmp_path), "--stages", "collect,tokenizer,train"]
    assert libero.main(argv) == 0
    capsys.readouterr()
    rc, err = run_cli(capsys, libero.main, argv + ["--set", "train.optim.peak_lr=1e-4"])
    assert_one_error(rc, err, RECIPE, "was started with other inputs", "train.optim.peak_lr", "--restart train")
    assert (tmp_path / "train" / "out.txt").read_text() == "train"  # the finished stage is left as it was


def test_recipe_overrides_keep_their_types():
    cfg = libero.apply_overrides(libero.load_config(LIBERO + ":tiny"), [
        "train.optim.peak_lr=1e-4", "evaluate.envs_per_task=12", "train.run.progress=true",
        "evaluate.settings.1.decode=bl35", "train.layout.sensor_lens=3,4"])
    assert cfg["train"]["optim"]["peak_lr"] == 1e-4 and cfg["evaluate"]["envs_per_task"] == 12
    assert cfg["train"]["run"]["progress"] is True and cfg["evaluate"]["settings"][1]["decode"] == "bl35"
    assert cfg["train"]["layout"]["sensor_lens"] == [3, 4]
    with pytest.raises(ConfigError, match=r"evaluate.settings is a list of 2; '7' is not an index"):
        libero.apply_overrides(cfg, ["evaluate.settings.7.decode=bl7"])


@pytest.mark.parametrize("variant", ["", "tiny", "quick", "quick,sim=hybrid,tok_downsample=16,tok_seconds=300",
                                     "quick,sim=warp,suites=spatial+goal", "tiny,ablation=po_only",
                                     "tiny,ablation=tau_sweep", "ablation=no_cache", "tiny,tokenizer=lfq",
                                     "tiny,tok_downsample=16", "tiny,episodes=5,steps=3,eval_episodes=2,tasks=0+3"])
def test_shipped_recipe_variants_pass_the_checks(tmp_path, variant):
    train_cfg = check_recipe_config(libero.load_config(f"{LIBERO}:{variant}"), str(tmp_path),
                                    eval_kwargs=stage_evaluate.eval_kwargs)
    assert train_cfg.run.max_steps >= 1


def test_pipeline_section_lists_every_loader_option():
    assert {f for f in PipelineSection.__dataclass_fields__} == set(PIPELINE_DEFAULTS)


@pytest.mark.parametrize("spec", ["stage1_oxe.py", "stage1_oxe.py:tiny", "stage1_oxe.py:segment=2",
                                  "stage1_oxe.py:tiny,data=synthetic", "stage1_oxe.py:preset=1b", "tokenizer_mjx.py",
                                  "tokenizer_mjx.py:tiny", "tokenizer_mjx.py:downsample=16", "rl_remask.py",
                                  "rl_remask.py:tiny", "rl_remask.py:suite=long,envs=4"])
def test_shipped_train_configs_pass_the_checks(spec):
    cfg = load_config_file(os.path.join(ROOT, "configs", spec))
    if cfg.get("kind") == "tokenizer" or cfg.get("kind") == "rl" and "tiny" in spec:
        train.check_config(cfg)
    else:  # the files they name (a trained policy, the paper run's tokenizer and shards) are not here
        (rl_config.from_dict if cfg.get("kind") == "rl" else config_lib.from_dict)(cfg)


# ---- evaluate.py -----------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def two_source_checkpoint(tmp_path_factory):
    d = load_config_file(STAGE1 + ":tiny,data=synthetic")
    cfg = config_lib.from_dict(d)
    _, params = model_lib.init(cfg.model_config(), jax.random.key(0))
    (stats,) = compute_action_stats(generate_dataset(0, 4, image_size=32, num_steps=8)).values()
    path = str(tmp_path_factory.mktemp("ckpt") / "checkpoints")
    return save_weights(path, cfg, params, {"fractal": stats, "bridge": stats})


@pytest.mark.parametrize("extra, fragments", [
    ([], ["holds action statistics for several sources (bridge, fractal)", "choose one with --source NAME"]),
    (["--source", "fractl"], ["--source 'fractl'", "did you mean 'fractal'"]),
])
def test_evaluate_names_the_source_flag(tmp_path, capsys, two_source_checkpoint, extra, fragments):
    out = tmp_path / "eval"
    rc, err = run_cli(capsys, eval_cli.main, ["--checkpoint", two_source_checkpoint, "--out", str(out), "--suites",
                                              "spatial", "--tasks", "0", "--episodes", "1", *extra])
    line = assert_one_error(rc, err, "evaluate.py", *fragments)
    assert "Policy.load" not in line
    assert not out.exists()


# ---- the other CLIs --------------------------------------------------------------------------------------
@pytest.mark.parametrize("fn, prog, argv, fragments", [
    (collect.main, "python -m dynin_jax.recipes.collect_demos", ["--suite", "spatail"],
     ["--suite: unknown suite 'spatail'", "did you mean 'spatial'"]),
    (collect.main, "python -m dynin_jax.recipes.collect_demos", ["--suite", "spatial", "--tasks", "0,11"],
     ["--tasks: '11' is not a task index of libero_spatial (0..9)"]),
    (collect.main, "python -m dynin_jax.recipes.collect_demos", ["--suite", "spatial", "--tasks", "a"],
     ["--tasks: 'a' is not a task index"]),
    (collect.main, "python -m dynin_jax.recipes.collect_demos", ["--suite", "spatial", "--image-size", "5000"],
     ["--image-size: image_size 5000x5000 is outside"]),
    (collect.main, "python -m dynin_jax.recipes.collect_demos", ["--suite", "spatial", "--impl", "warp"],
     ["--impl warp is an MJX implementation"]),
    (collect.main, "python -m dynin_jax.recipes.collect_demos", ["--suite", "spatial", "--episodes", "0"],
     ["--episodes must be in 1..50"]),
    (collect.main, "python -m dynin_jax.recipes.collect_demos",
     ["--suite", "spatial", "--init", "random", "--episodes", "1001"],
     ["--episodes must be in 1..1000 with --init random"]),
    (experts.main, "python -m dynin_jax.envs.mjx_libero.experts", ["--suite", "gaol"], ["did you mean 'goal'"]),
    (experts.main, "python -m dynin_jax.envs.mjx_libero.experts", ["--suite", "goal", "--tasks", "99"],
     ["--tasks: '99' is not a task index of libero_goal"]),
    (init_states.main, "python -m dynin_jax.envs.mjx_libero.generate_init_states", ["--suite", "lng"],
     ["did you mean 'long'"]),
    (visualize.main, "python -m dynin_jax.envs.mjx_libero.visualize", ["video", "--task", "libero_spatail/0"],
     ["--task: unknown suite 'libero_spatail'", "did you mean 'libero_spatial'"]),
    (visualize.main, "python -m dynin_jax.envs.mjx_libero.visualize", ["video", "--task", "libero_spatial/42"],
     ["--task: task index 42 out of range"]),
    (visualize.main, "python -m dynin_jax.envs.mjx_libero.visualize", ["sheet", "--size", "3"],
     ["--size: image_size 3x3 is outside"]),
    (sim_frames.main, "python -m dynin_jax.recipes.sim_frames", ["--suites", "libero_spatail"],
     ["--suites: unknown suite 'libero_spatail'", "did you mean 'libero_spatial'"]),
    (sim_frames.main, "python -m dynin_jax.recipes.sim_frames", ["--image-size", "7"],
     ["--image-size: image_size 7x7"]),
])
def test_other_clis_check_flags_before_writing(tmp_path, capsys, fn, prog, argv, fragments):
    out = tmp_path / "out"
    suffix = {visualize.main: str(out / "x.gif"), sim_frames.main: str(out / "frames.npz")}.get(fn, str(out))
    argv = argv + ([] if fn in (experts.main, init_states.main) else ["--out", suffix])
    before = set(os.listdir(os.path.dirname(init_states.path("libero_spatial"))))
    rc, err = run_cli(capsys, fn, argv)
    assert_one_error(rc, err, prog, *fragments)
    assert not out.exists()
    assert set(os.listdir(os.path.dirname(init_states.path("libero_spatial")))) == before


def test_sim_frames_checks_the_output_directory_first(tmp_path, capsys):
    rc, err = run_cli(capsys, sim_frames.main, ["--out", str(tmp_path / "missing" / "f.npz")])
    assert_one_error(rc, err, "python -m dynin_jax.recipes.sim_frames", "directory", "does not exist")


def test_converter_errors_name_the_program(tmp_path, capsys):
    rc, err = run_cli(capsys, to_torch.main, [str(tmp_path / "nothing"), str(tmp_path / "hf")])
    assert_one_error(rc, err, "python -m dynin_jax.convert.to_torch", "cannot read checkpoint")
    assert not (tmp_path / "hf").exists()


def test_torch_reference_checks_its_inputs(tmp_path, capsys):
    pytest.importorskip("torch")
    torch_reference = importlib.import_module("dynin_jax.convert.torch_reference")
    rc, err = run_cli(capsys, torch_reference.main, [str(tmp_path), "--ids", "1,2"])
    assert_one_error(rc, err, "python -m dynin_jax.convert.torch_reference", "no config.json")
    (tmp_path / "config.json").write_text(json.dumps({}))
    rc, err = run_cli(capsys, torch_reference.main, [str(tmp_path), "--ids", "1,x"])
    assert_one_error(rc, err, "python -m dynin_jax.convert.torch_reference", "--ids '1,x'")


# ---- the shared helpers ----------------------------------------------------------------------------------
def test_variants_overrides_and_checks():
    assert parse_variants("tiny,steps=3", {"tiny": bool, "steps": int}) == {"tiny": True, "steps": 3}
    assert parse_variants("a=x", {"a", "b"}) == {"a": "x"}  # untyped: values stay strings
    with pytest.raises(ConfigError, match=r"unknown config variant 'stpes'; did you mean 'steps'\?"):
        parse_variants("stpes=3", {"tiny": bool, "steps": int})
    with pytest.raises(ConfigError, match=r"'tiny' takes no value"):
        parse_variants("tiny=1", {"tiny": bool})
    cfg = {"run": {"n": 1, "lr": 0.1, "on": True, "name": "x", "opt": None, "xs": [1]}}
    for key, text, want in (("n", "4", 4), ("lr", "2", 2.0), ("on", "off", False), ("name", "12", "12"),
                            ("opt", "null", None), ("opt", "3", 3), ("xs", "[5, 6]", [5, 6]),
                            ("xs", "a,b", ["a", "b"])):
        set_override(cfg, f"run.{key}", text, "--x")
        assert cfg["run"][key] == want and type(cfg["run"][key]) is type(want)
        cfg["run"].update(n=1, lr=0.1, on=True, name="x", opt=None, xs=[1])
    with pytest.raises(ConfigError, match=r"--x: run.n must be an int, got '1e3'"):
        set_override(cfg, "run.n", "1e3", "--x")
    with pytest.raises(ConfigError, match=r"unknown key 'rn' \(did you mean 'run'\?\)"):
        set_override(cfg, "rn.n", "1", "--x")
    for value, tp in ((True, int), (1, bool), ("1", float), ([1, "a"], tuple[int, ...]),
                      ({"po": "x"}, dict[str, float])):
        with pytest.raises(ConfigError, match="must be"):
            check_type("f", value, tp)
    check_type("f", 3, float)
    check_type("f", None, int | None)
    for value, rule in ((float("nan"), ">= 0"), (float("inf"), "> 0"), (0, "(0, 1]"), (1, "[0, 1)")):
        with pytest.raises(ConfigError, match=r"f=.* must be"):
            check_range("f", value, rule)
    check_range("f", 1, "(0, 1]")


def test_typed_sections_reject_wrong_types():
    d = load_config_file(STAGE1 + ":tiny,data=synthetic")
    d["layout"]["po_goal"] = 1
    with pytest.raises(ConfigError, match=r"layout.po_goal=1 must be a bool"):
        config_lib.from_dict(d)
    d = load_config_file(STAGE1 + ":tiny,data=synthetic")
    del d["layout"]["image_tokens"]
    with pytest.raises(ConfigError, match=r"needs layout.image_tokens"):
        config_lib.from_dict(d)
