"""Report page structure from a fabricated workdir, the EvalConfig mapping against dynin_jax.eval, and
the LFQ tokenizer stage on fake demo shards."""

import json
import os

import numpy as np

from dynin_jax.recipes import stages as st
from dynin_jax.recipes.libero import Recipe, load_config
from dynin_jax.recipes.stage_evaluate import eval_kwargs
from dynin_jax.recipes.report import SECTIONS

from recipe_resume_test import _fake_collect_task  # noqa: E402  (tests/recipes is on sys.path)

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
CFG = os.path.join(ROOT, "configs", "libero_small.py")


def _fabricate(root, cfg):
    r = Recipe(cfg, root)
    st.Unit(root, "collect").finish({}, [], {"per_suite": {"libero_spatial": {"attempted": 3, "success": 3,
                                                                              "train": 2, "heldout": 1}},
                                            "expert_success": {"libero_spatial": 1.0}, "train_episodes": 2,
                                            "heldout_episodes": 1})
    st.Unit(root, "tokenizer").finish({}, [], {"kind": "color_grid", "tokens_per_image": 16,
                                              "eval": {"psnr": 15.0, "ssim": 0.2}})
    st.Unit(root, "train").finish({}, [], {"step": 8, "params": 1_000_000, "wall_s": 12.0})
    os.makedirs(os.path.join(root, "train"), exist_ok=True)
    with open(os.path.join(root, "train", "metrics.jsonl"), "w") as f:
        for s in (2, 4, 6, 8):
            f.write(json.dumps({"step": s, "loss": 4.0 / s, "po/loss": 3.0 / s, "wm/loss": 5.0 / s,
                                "gp/loss": 4.5 / s, **({"tu/loss": 5.5 / s} if s % 4 == 0 else {})}) + "\n")
        f.write('{"step": 9, "lo')  # a line cut by a kill is ignored
    act = {"composition": "action_only", "decode": "bl7", "cache": "prefix", "acc_at_0.1": 0.5, "mae": 0.2,
           "token_acc": 0.4, "evals_per_chunk": 5.0, "query_ms": 10.0}
    img = {"psnr": 20.0, "ssim": 0.5, "copy_current": {"psnr": 25.0, "ssim": 0.9},
           "copy_initial": {"psnr": 14.0, "ssim": 0.6}, "tokenizer_recon": {"psnr": 28.0, "ssim": 0.95}}
    st.write_json(os.path.join(root, "evaluate", "offline", "offline.json"),
                  {"action": {"action_only__bl7": act}, "wm": img, "goal": img, "num_samples": 2})
    for i, s in enumerate(cfg["evaluate"]["settings"]):
        d = os.path.join(root, "evaluate", "rollouts", s["name"])
        st.write_json(os.path.join(d, "results.json"), {
            "per_suite": {"spatial": 0.5 + 0.1 * i}, "macro_average": 0.5 + 0.1 * i, "wall_s": 3.0,
            "per_task": [{"suite": "libero_spatial", "task": 0, "success": 0.5, "episodes": 2,
                          "evals_per_chunk": 5.0 + i, "query_ms": 12.0}]})
        os.makedirs(os.path.join(d, "videos", "libero_spatial__0"), exist_ok=True)
        open(os.path.join(d, "videos", "libero_spatial__0", "ep00_success.mp4"), "wb").close()
    return r


def test_report_has_every_section_and_reads_the_files(tmp_path):
    cfg = load_config(CFG + ":tiny")
    r = _fabricate(str(tmp_path), cfg)
    # a setting from an earlier ablation run into the same workdir is reported too
    extra = {"name": "goal_guided__bl7__tau0.5", "composition": "goal_guided", "decode": "bl7", "episodes": None,
             "tau": 0.5}
    d = tmp_path / "evaluate" / "rollouts" / extra["name"]
    st.write_json(str(d / "_inputs.json"), {"setting": extra})
    st.write_json(str(d / "results.json"), {"per_suite": {"spatial": 0.25}, "macro_average": 0.25, "per_task": []})
    assert r.run(stages=["report"]) == {"report": "ran"}
    md = (tmp_path / "docs" / "results.md").read_text()
    for sec in SECTIONS:
        assert sec in md
    assert (tmp_path / "docs" / "training_curves.png").stat().st_size > 1000
    assert (tmp_path / "docs" / "success_per_suite.png").stat().st_size > 1000
    assert "**Headline:** goal-guided (c) with BL7 decoding reaches 60.0%" in md  # 2nd setting: 0.6
    assert "| action_only | bl7 |  | 50.0 | 50.0 | 5.00 | 12.0 | 2 |" in md
    assert "| action_only | bl7 | prefix | 0.500 | 0.2000 | 0.400 | 5.00 | 10.0 |" in md
    assert "| world model x_(t+H) | 20.00 | 0.500 | 25.00 / 0.900 | 28.00 / 0.950 |" in md
    assert "| tu | 0.6875 |" in md  # last logged value of an objective with low exposure
    assert "(../evaluate/rollouts/action_only__bl7/videos/libero_spatial__0/ep00_success.mp4)" in md
    assert "exposure PO:WM:TU:GP = 0.65:0.2:0.05:0.1" in md
    assert "| goal_guided | bl7 | tau=0.5 | 25.0 | 25.0 |" in md
    summary = json.loads((tmp_path / "docs" / "results_summary.json").read_text())
    assert [row["name"] for row in summary["success"]] == [s["name"] for s in cfg["evaluate"]["settings"]] + [
        extra["name"]]
    # nothing changed: the report is skipped; a new rollout result makes it run again
    assert Recipe(cfg, str(tmp_path)).run(stages=["report"]) == {"report": "skipped"}
    st.Unit(str(tmp_path), f"evaluate/rollouts/{cfg['evaluate']['settings'][0]['name']}").finish({}, [], {"x": 1})
    assert Recipe(cfg, str(tmp_path)).run(stages=["report"]) == {"report": "ran"}


def test_report_of_the_fast_recipe_states_protocol_curve_and_strips(tmp_path):
    from dynin_jax.eval.video import write_mp4
    cfg = load_config(CFG + ":fast,tiny")
    r = _fabricate(str(tmp_path), cfg)
    off = json.loads((tmp_path / "evaluate" / "offline" / "offline.json").read_text())
    off["action"]["action_only__bl7"]["mae_per_dim"] = [0.1, 0.2, 0.3, 0.04, 0.05, 0.06, 0.5]
    st.write_json(str(tmp_path / "evaluate" / "offline" / "offline.json"), off)
    for name, step in (("goal_guided__bl7", 8), ("goal_guided__bl7__checkpoint0", 4)):
        st.Unit(str(tmp_path), f"evaluate/rollouts/{name}").finish({}, [], {"checkpoint_step": step})
    rng = np.random.default_rng(0)  # a real rollout video: 45 frames of 16 px
    frames = rng.integers(0, 255, (45, 16, 16, 3), dtype=np.uint8)
    write_mp4(str(tmp_path / "evaluate" / "rollouts" / "goal_guided__bl7" / "videos" / "libero_spatial__0" /
                  "ep00_success.mp4"), frames)
    assert r.run(stages=["report"]) == {"report": "ran"}
    md = (tmp_path / "docs" / "results.md").read_text()
    assert "**Protocol.** Demos start from fresh layouts" in md and "2 training demos per task" in md
    # the curve: settings 1 (final, step 8, 60 %) and 2 (checkpoint 0, step 4, 70 %) of the fabricated results
    assert "| updates | success | episodes |\n|---|---|---|\n| 4 | 70.0% | 2 |\n| 8 | 60.0% | 2 |" in md
    assert (tmp_path / "docs" / "success_vs_updates.png").stat().st_size > 1000
    assert "| action_only | bl7 | 0.100 | 0.200 | 0.300 | 0.040 | 0.050 | 0.060 | 0.500 |" in md
    strip = np.asarray(__import__("PIL.Image", fromlist=["Image"]).open(tmp_path / "docs" / "rollout_success.png"))
    assert strip.shape == (16, 16 * 4, 3)  # frames 0, 20, 40 and the last (44)
    assert "![success](rollout_success.png)" in md


def test_eval_kwargs_make_a_valid_eval_config(tmp_path):
    from dynin_jax.eval import EvalConfig
    from dynin_jax.eval.config import units, validate
    cfg = load_config(CFG + ":ablation=tau_sweep")
    e = cfg["evaluate"]
    for s in e["settings"]:
        kw = eval_kwargs(s, e, checkpoint=str(tmp_path), out=str(tmp_path / "o"),
                         suites=["spatial", "object"], tasks="0,3")
        c = EvalConfig(**kw)
        validate(c)
        assert c.decode == s["decode"] and c.composition == s["composition"] and c.tasks == (0, 3)
        assert c.episodes == (s["episodes"] or e["episodes"]) and c.instructions is None
        assert [u.key for u in units(c)] == ["libero_spatial__0", "libero_spatial__3", "libero_object__0",
                                             "libero_object__3"]


def test_lfq_tokenizer_stage_on_fake_demos(tmp_path, monkeypatch):
    import dynin_jax.envs.mjx_libero.collect as collect_mod
    monkeypatch.setattr(collect_mod, "collect_task", _fake_collect_task)
    cfg = load_config(CFG + ":tiny,tokenizer=lfq")
    cfg["collect"].update(episodes_per_task=3, heldout_per_task=1)
    tc = cfg["tokenizer"]["config"]
    tc["optim"].update(total_steps=3, warmup_steps=1)
    tc["run"].update(max_steps=3, log_every=3, eval_every=3, save_every=3)
    cfg["tokenizer"]["heldout_frames"] = 8
    r = Recipe(cfg, str(tmp_path))
    assert r.run(stages=["collect", "tokenizer"]) == {"collect": "ran", "tokenizer": "ran"}
    m = st.Unit(str(tmp_path), "tokenizer").marker()["summary"]
    assert m["kind"] == "lfq" and m["step"] == 3 and m["tokens_per_image"] == 16 and "psnr" in m["eval"]
    from dynin_jax.tokenizers.vision.checkpoint_io import CheckpointVisionTokenizer as LFQVision
    from dynin_jax.tokens import TokenSpace
    space = TokenSpace.tiny()
    v = LFQVision(r.tokenizer_dir, space)
    ids = v.encode(np.zeros((2, 32, 32, 3), np.uint8))
    assert ids.shape == (2, 16) and v.num_tokens(32, 32) == 16
    assert ids.min() >= space.vision_start and ids.max() < space.vision_start + space.vision_size
    assert v.decode(ids).shape == (2, 32, 32, 3)
    assert r.train_config()["data"]["vision_tokenizer"] == r.tokenizer_dir
    assert Recipe(cfg, str(tmp_path)).run(stages=["tokenizer"]) == {"tokenizer": "skipped"}


def test_report_says_when_training_stopped_early(tmp_path):
    cfg = load_config(CFG + ":tiny")
    r = _fabricate(str(tmp_path), cfg)
    note = "stopped early by the train budget (60 s) at step 6 of 8"
    st.Unit(str(tmp_path), "train").finish({}, [], {"step": 6, "params": 1_000_000, "wall_s": 12.0,
                                                    "stopped_early": note})
    assert r.run(stages=["report"]) == {"report": "ran"}
    md = (tmp_path / "docs" / "results.md").read_text()
    assert "6 updates of" in md
    assert f"Training was {note} (`--train-budget-s`)" in md and "set for 8 steps, did not finish" in md
