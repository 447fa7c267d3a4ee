"""The tiny recipe end to end on CPU: simulator demos -> (color-grid) tokenizer -> tiny policy ->
offline metrics + mjx_libero rollouts -> docs/results.md; a second invocation skips every stage; a
truncated demo shard is detected and only its task is collected again.

About a minute with a warm compilation cache, three cold on a 2-core CPU: the one test that runs the whole
recipe (issue 11 asks for it in the suite); the structural tests are recipe_resume_test.py,
recipe_report_test.py and libero_config_test.py.
"""

import json
import os


from dynin_jax.recipes import stages as st
from dynin_jax.recipes.libero import STAGES, Recipe, load_config, run_recipe

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
CFG = os.path.join(ROOT, "configs", "libero_small.py")


def test_tiny_recipe_end_to_end_and_resume(tmp_path, monkeypatch):
    cfg = load_config(CFG + ":tiny")
    root = str(tmp_path / "run")
    status = run_recipe(cfg, root)
    expected = {s: "ran" for s in STAGES}
    assert status == expected

    # files of every stage
    assert os.path.exists(os.path.join(root, "shards", "mjx_libero", "stats.json"))
    ck = st.Unit(root, "train").marker()["summary"]
    assert ck["step"] == cfg["train"]["run"]["max_steps"]
    assert os.path.isdir(os.path.join(root, "train", "checkpoints", str(ck["step"])))
    off = json.load(open(os.path.join(root, "evaluate", "offline", "offline.json")))
    assert set(off["action"]) == {"action_only__bl7", "goal_guided__bl7"}
    for m in off["action"].values():
        assert 0 <= m["acc_at_0.1"] <= 1 and m["mae"] >= 0 and 1 <= m["evals_per_chunk"] <= 35
    assert {"psnr", "ssim", "copy_current", "tokenizer_recon"} <= set(off["wm"]) and "psnr" in off["goal"]
    for s in cfg["evaluate"]["settings"]:
        res = json.load(open(os.path.join(root, "evaluate", "rollouts", s["name"], "results.json")))
        assert set(res["per_suite"]) and 0.0 <= res["macro_average"] <= 1.0
        assert res["episodes"] == len(res["per_task"]) * cfg["evaluate"]["episodes"]
    md = open(os.path.join(root, "docs", "results.md")).read()
    assert "## LIBERO success (mjx_libero rollouts)" in md and "goal_guided | bl7" in md
    assert os.path.exists(os.path.join(root, "docs", "training_curves.png"))

    # resume: everything skipped, no work
    again = run_recipe(cfg, root)
    assert all(v == "skipped" for v in again.values())

    # rollouts under a time limit: past the eval deadline no task starts; the stage says so and a rerun finishes
    from dynin_jax.eval import runner
    real_past = runner._past
    first = cfg["evaluate"]["settings"][0]["name"]
    table = json.load(open(os.path.join(root, "evaluate", "rollouts", first, "results.json")))["per_task"]
    monkeypatch.setattr(runner, "_past", lambda d: d > 0)
    r = Recipe(cfg, root, time_limit_s=3600.0)
    cut = r.run(stages=["evaluate"], restart=["evaluate"])
    assert cut == {"evaluate": "incomplete"} and r.notes["evaluate"].startswith(f"time limit during {first} (0 / ")
    monkeypatch.setattr(runner, "_past", real_past)
    assert Recipe(cfg, root, time_limit_s=3600.0).run(stages=["evaluate"]) == {"evaluate": "ran"}
    again = json.load(open(os.path.join(root, "evaluate", "rollouts", first, "results.json")))["per_task"]
    assert [(t["task"], t["successes"], t["episodes"]) for t in again] == \
        [(t["task"], t["successes"], t["episodes"]) for t in table]

    # a corrupted demo shard: the collect stage notices and rebuilds only that task
    shard = st.Unit(root, "collect/tasks/libero_spatial__0").marker()["outputs"]
    demo = next(p for p in shard if p.startswith("demos/"))
    with open(os.path.join(root, demo), "r+b") as f:
        f.truncate(1000)
    third = Recipe(cfg, root).run(stages=["collect"])
    assert third == {"collect": "ran"}
    assert not st.Unit(root, "collect").problems(Recipe(cfg, root).inputs("collect"))
