"""configs/libero_small.py: paper settings, variants and ablation hooks (structure only)."""

import os

import pytest

from dynin_jax.recipes.libero import apply_overrides, load_config
from dynin_jax.train import config as config_lib

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
CFG = os.path.join(ROOT, "configs", "libero_small.py")


def _cfg(variant=""):
    return load_config(CFG + (f":{variant}" if variant else ""))


def _train_config(cfg):
    tc = dict(cfg["train"])
    tc["data"] = {**tc["data"], "path": "/nonexistent", "vision_tokenizer": "color_grid"}
    return config_lib.from_dict(tc)


def test_full_default_has_the_paper_stage2_settings():
    c = _cfg()
    o = c["train"]["objectives"]
    assert o["exposure"] == {"po": 0.65, "wm": 0.20, "tu": 0.05, "gp": 0.10}
    assert o["lambdas"] == {"po": 1.0, "wm": 1.0, "tu": 1.0, "gp": 1.0}
    assert o["bin_mae_beta"] == 0.0  # Stage 2: no expected-bin MAE auxiliary
    assert c["train"]["tokens"]["num_bins"] == 32
    assert c["train"]["layout"]["action_len"] == 35 == 5 * 7
    assert c["train"]["model"]["preset"] == "small"
    assert c["train"]["layout"]["po_goal"] and o["po_goal_dropout"] > 0
    assert c["suites"] == "all" and c["tokenizer"]["kind"] == "lfq"
    # 128 px with the x8 LFQ tokenizer gives the layout's 256 image tokens
    t = c["tokenizer"]["config"]
    assert (t["data"]["image_size"] // t["model"]["downsample"]) ** 2 == c["train"]["layout"]["image_tokens"]
    assert t["data"]["image_size"] == c["train"]["data"]["image_size"] == c["collect"]["image_size"]
    cfg = _train_config(c)
    assert cfg.data.source == "mcap" and cfg.objectives.po_goal_dropout == o["po_goal_dropout"]
    names = {(s["composition"], s["decode"]) for s in c["evaluate"]["settings"]}
    assert names == {(a, d) for a in ("action_only", "goal_guided") for d in ("base", "bl7", "bl35")}
    assert len({s["name"] for s in c["evaluate"]["settings"]}) == 6


def test_tiny_variant_is_small_and_consistent():
    c = _cfg("tiny")
    cfg = _train_config(c)
    assert cfg.model.preset == "tiny" and cfg.run.max_steps <= 20
    assert c["collect"]["episodes_per_task"] <= 5 and c["collect"]["tasks"] == "0"
    assert c["tokenizer"]["kind"] == "color_grid"
    assert (c["train"]["data"]["image_size"] // c["tokenizer"]["patch"]) ** 2 == c["train"]["layout"]["image_tokens"]
    lfq = _cfg("tiny,tokenizer=lfq")
    t = lfq["tokenizer"]["config"]
    assert lfq["tokenizer"]["kind"] == "lfq" and 2 ** t["model"]["bits"] <= 256  # tiny vision block
    assert (t["data"]["image_size"] // t["model"]["downsample"]) ** 2 == lfq["train"]["layout"]["image_tokens"]


def test_ablation_variants():
    po = _cfg("ablation=po_only")
    assert po["train"]["objectives"]["exposure"] == {"po": 1.0}
    assert not po["train"]["layout"]["po_goal"] and po["train"]["objectives"]["po_goal_dropout"] == 0.0
    assert {s["composition"] for s in po["evaluate"]["settings"]} == {"action_only"}
    _train_config(po)  # still a valid train config
    base = _cfg()
    nc = _cfg("ablation=no_cache")
    extra = [s for s in nc["evaluate"]["settings"] if s.get("cache") == "none"]
    assert {s["composition"] for s in extra} == {"action_only", "goal_guided"}
    assert all(s["decode"] == "bl7" for s in extra)
    assert nc["train"] == base["train"]  # same checkpoint: the earlier stages are reused
    tau = _cfg("ablation=tau_sweep")
    taus = sorted(s["tau"] for s in tau["evaluate"]["settings"] if "tau" in s)
    assert len(taus) >= 4 and 0.9 not in taus and min(taus) < 0.9 < max(taus)
    names = [s["name"] for s in tau["evaluate"]["settings"]]
    assert len(names) == len(set(names))
    with pytest.raises(ValueError, match="ablation"):
        _cfg("ablation=nope")


def test_overrides_and_unknown_keys():
    c = apply_overrides(_cfg("tiny"), ["train.optim.peak_lr=1e-4", "evaluate.episodes=3", "suites=spatial+object"])
    assert c["train"]["optim"]["peak_lr"] == 1e-4 and c["evaluate"]["episodes"] == 3
    assert c["suites"] == "spatial+object"
    with pytest.raises(ValueError, match="unknown key"):
        apply_overrides(c, ["train.optim.peak_lrr=1"])
    with pytest.raises(ValueError, match="unknown config variant"):
        _cfg("tiny,bogus=1")


def test_quick_and_eval_episodes_variants():
    q = _cfg("quick")
    assert q["train"]["run"]["max_steps"] == q["train"]["optim"]["total_steps"] < _cfg()["train"]["run"]["max_steps"]
    assert q["collect"]["episodes_per_task"] > q["collect"]["heldout_per_task"] >= 1
    assert q["train"]["model"]["preset"] == "small"  # same model, smaller budget
    assert _train_config(q).model_config().vocab_size >= 139520
    e = _cfg("eval_episodes=7")
    assert e["evaluate"]["episodes"] == 7 and all(s["episodes"] is None for s in e["evaluate"]["settings"])


def test_tok_downsample_and_tok_seconds_variants():
    for variant, tokens in (("tok_downsample=16", 64), ("tok_downsample=8", 256), ("tiny,tok_downsample=16", 4),
                            ("tiny,tokenizer=lfq,tok_downsample=16", 4)):
        c = _cfg(variant)
        t = c["tokenizer"]["config"]
        assert t["model"]["downsample"] == c["tokenizer"]["patch"] == int(variant.split("=")[-1])
        assert c["train"]["layout"]["image_tokens"] == tokens
        assert (c["train"]["data"]["image_size"] // t["model"]["downsample"]) ** 2 == tokens
        _train_config(c)
    assert _cfg("quick,tok_seconds=300")["tokenizer"]["config"]["run"]["time_limit_s"] == 300.0
    with pytest.raises(ValueError, match="tok_downsample=4"):
        _cfg("tok_downsample=4")


def test_sim_warp_variant_routes_demos_and_rollouts_through_mjx_warp(tmp_path):
    from dynin_jax.eval import EvalConfig
    from dynin_jax.recipes.demos import TaskJob
    from dynin_jax.recipes.stage_evaluate import eval_kwargs
    c = _cfg("quick,sim=warp")
    assert (c["collect"]["backend"], c["collect"]["impl"], c["collect"]["workers"]) == ("mjx", "warp", 4)
    assert c["collect"]["num_envs"] == c["collect"]["episodes_per_task"]  # one batch per task
    assert _cfg("quick,sim=warp,episodes=9")["collect"]["num_envs"] == 9
    assert _cfg("quick")["collect"]["num_envs"] == 8
    e = c["evaluate"]
    assert (e["backend"], e["impl"], e["worker_kind"], e["envs_per_task"]) == ("mjx", "warp", "thread", 12)
    kw = eval_kwargs(e["settings"][0], e, checkpoint="ck", out=str(tmp_path), suites=["spatial"], tasks="")
    cfg = EvalConfig(**kw)
    assert (cfg.backend, cfg.impl, cfg.envs_per_task, cfg.num_envs) == ("mjx", "warp", 12, 480)
    plain = EvalConfig(**eval_kwargs(e["settings"][0], _cfg("quick")["evaluate"], checkpoint="ck",
                                     out=str(tmp_path), suites=["spatial"], tasks=""))
    assert (plain.backend, plain.impl, plain.envs_per_task) == ("c", "jax", None)
    job = TaskJob("libero_spatial", 0, "t", str(tmp_path), 3, 1, 3, 32, "mjx", True, "warp")
    assert job.impl == "warp" and TaskJob("s", 0, "t", "r", 3, 1, 3, 32, "c", True).impl == "jax"
    with pytest.raises(ValueError, match=r"sim='gpu'; expected 'c'"):
        _cfg("sim=gpu")


def test_sim_hybrid_variant_runs_c_physics_into_the_warp_renderer(tmp_path):
    from dynin_jax.eval import EvalConfig
    from dynin_jax.recipes.stage_evaluate import eval_kwargs
    c = _cfg("quick,sim=hybrid")
    assert (c["collect"]["backend"], c["collect"]["renderer"]) == ("c", "warp")
    assert c["collect"]["workers"] >= 1 and c["collect"]["num_envs"] == c["collect"]["episodes_per_task"]
    e = c["evaluate"]
    kw = eval_kwargs(e["settings"][0], e, checkpoint="ck", out=str(tmp_path), suites=["spatial"], tasks="")
    cfg = EvalConfig(**kw)
    assert (cfg.backend, cfg.impl, cfg.renderer, cfg.worker_kind) == ("c", "jax", "warp", "process")
    assert _cfg("quick")["evaluate"]["renderer"] == "auto"


def test_worker_environ_keeps_only_warp_rendering_workers_on_the_accelerator():
    from dynin_jax.eval.worker_env import worker_environ
    assert worker_environ()["JAX_PLATFORMS"] == "cpu" and worker_environ("cpu")["CUDA_VISIBLE_DEVICES"] == ""
    w = worker_environ("warp")
    assert "JAX_PLATFORMS" not in w and "CUDA_VISIBLE_DEVICES" not in w
    assert w["XLA_PYTHON_CLIENT_PREALLOCATE"] == "false"


def test_warp_rendering_workers_run_without_warp_graph_capture_unless_asked(monkeypatch):
    from dynin_jax.eval.worker_env import worker_environ
    from dynin_jax.envs.mjx_libero.physics.mjx_backend import GRAPH_MODES
    monkeypatch.delenv("DYNIN_WARP_GRAPH_MODE", raising=False)
    assert worker_environ("warp", 2)["DYNIN_WARP_GRAPH_MODE"] == "none" and "none" in GRAPH_MODES
    assert "DYNIN_WARP_GRAPH_MODE" not in worker_environ("cpu") and "DYNIN_WARP_GRAPH_MODE" not in worker_environ()
    monkeypatch.setenv("DYNIN_WARP_GRAPH_MODE", "warp_staged")
    assert worker_environ("warp")["DYNIN_WARP_GRAPH_MODE"] == "warp_staged"


def test_rendering_workers_are_spread_over_the_visible_gpus(monkeypatch):
    import multiprocessing as mp

    from dynin_jax.eval.worker_env import pin_worker_gpu, visible_gpus, worker_environ
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "0,1,2")
    assert visible_gpus() == ["0", "1", "2"]
    assert [worker_environ("warp", i)["CUDA_VISIBLE_DEVICES"] for i in range(5)] == ["0", "1", "2", "0", "1"]
    assert "CUDA_VISIBLE_DEVICES" not in worker_environ("warp")               # no index: the parent's view
    assert worker_environ("cpu", 1)["CUDA_VISIBLE_DEVICES"] == ""             # CPU workers stay off GPUs
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "5")
    assert "CUDA_VISIBLE_DEVICES" not in worker_environ("warp", 3)            # one GPU: nothing to choose
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "4,7")
    env = dict(os.environ)
    monkeypatch.setattr(os, "environ", env)
    counter = mp.get_context("spawn").Value("i", 0)
    seen = []
    for _ in range(3):                                                        # three pool processes start
        pin_worker_gpu(counter, "warp")
        seen.append(env["CUDA_VISIBLE_DEVICES"])
        env["CUDA_VISIBLE_DEVICES"] = "4,7"                                   # each starts from the parent's env
    assert seen == ["4", "7", "4"] and counter.value == 3
