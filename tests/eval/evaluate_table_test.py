"""The evaluation table of a fake policy with known outcomes is exact, whatever the lane layout; the
JSON, CSV and Markdown outputs agree; policy goals are reset per slot, whenever a slot starts an episode."""

import csv
import json

import numpy as np
import pytest

from dynin_jax.eval import EvalConfig, run_evaluation
from dynin_jax.eval.fakes import FakeEnvFactory, FakePolicy

OFFSET = {"libero_spatial": 0, "libero_object": 1}


def expected(suites, tasks, episodes):
    """Independent statement of the fake's rule: episode i of task k succeeds iff (i + 2k + off) % 3 != 0,
    after 2 + i % 4 steps."""
    rows = {}
    for s in suites:
        for k in tasks:
            ok = [i for i in range(episodes) if (i + 2 * k + OFFSET[s]) % 3 != 0]
            rows[(s, k)] = (len(ok), float(np.mean([2 + i % 4 for i in ok])) if ok else None)
    return rows


def run(tmp_path, name="out", **kw):
    base = dict(out=str(tmp_path / name), policy="checkpoint", suites=("spatial", "object"), tasks=(0, 1, 2),
                episodes=7, num_envs=6, envs_per_task=3, progress=False)
    base.update(kw)
    pol = FakePolicy(horizon=3, query_ms=12.5, evals=4.0)
    return run_evaluation(EvalConfig(**base), env_factory=FakeEnvFactory(max_steps=12), policy=pol), pol


@pytest.mark.parametrize("layout", [dict(num_envs=6, envs_per_task=3, groups=2, workers=2),
                                    dict(num_envs=7, envs_per_task=7, groups=1, workers=1),
                                    dict(num_envs=8, envs_per_task=2, groups=3, workers=2, execute_steps=2)])
def test_table_is_exact(tmp_path, layout):
    s, _ = run(tmp_path, **layout)
    exp = expected(("libero_spatial", "libero_object"), (0, 1, 2), 7)
    assert [(r["suite"], r["task"]) for r in s["per_task"]] == list(exp)
    for r in s["per_task"]:
        n_ok, steps = exp[(r["suite"], r["task"])]
        assert (r["successes"], r["episodes"]) == (n_ok, 7)
        assert r["success"] == pytest.approx(n_ok / 7)
        assert r["mean_steps"] == pytest.approx(steps)
        assert r["evals_per_chunk"] == 4.0 and r["query_ms"] == 12.5
    for suite in ("libero_spatial", "libero_object"):
        want = np.mean([exp[(suite, k)][0] / 7 for k in (0, 1, 2)])
        assert s["per_suite"][suite] == pytest.approx(want)
    assert s["macro_average"] == pytest.approx(np.mean(list(s["per_suite"].values())))
    assert s["latency"]["query_ms"]["p50"] == 12.5 and s["latency"]["evals_per_chunk"]["p90"] == 4.0
    assert s["episodes"] == 42
    assert s["execute_steps"] == layout.get("execute_steps", 3)


def test_json_csv_md_agree(tmp_path):
    s, _ = run(tmp_path)
    out = tmp_path / "out"
    assert json.loads((out / "results.json").read_text()) == json.loads(json.dumps(s))
    rows = list(csv.DictReader(open(out / "results.csv")))
    assert len(rows) == len(s["per_task"])
    for r, t in zip(rows, s["per_task"]):
        assert (r["suite"], int(r["task"]), int(r["successes"]), int(r["episodes"])) == \
               (t["suite"], t["task"], t["successes"], t["episodes"])
        assert float(r["success"]) == pytest.approx(t["success"])
    md = (out / "results.md").read_text()
    for t in s["per_task"]:
        assert f"| {t['successes']}/{t['episodes']} | {100 * t['success']:.1f} |" in md
    assert f"| clean | {100 * s['per_suite']['libero_spatial']:.1f} | {100 * s['per_suite']['libero_object']:.1f} | " \
           f"{100 * s['macro_average']:.1f} |" in md
    png = (out / "success_per_task.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    for t in s["per_task"]:
        f = out / "tasks" / f"{t['suite']}__{t['task']}.json"
        assert len(json.loads(f.read_text())["episodes"]) == 7


def test_goal_reset_rows_follow_refilled_slots(tmp_path):
    # one lane of 3 slots, horizon 3 (chunk boundaries every 3 steps), 7 episodes of spatial/0, max_steps 12:
    # episodes 1, 2, 4, 5 succeed after 3, 4, 2, 3 steps; 0, 3, 6 run 12 steps. Slots start 0, 1, 2; at t=3
    # slot 1 (ep 1 done) gets ep 3, at t=6 slot 2 (ep 2) gets ep 4, at t=9 slot 2 gets ep 5, at t=12 slot 0
    # (ep 0; ep 5 also ended) gets ep 6 and slot 2 idles: the policy forgets exactly the refilled slots
    s, pol = run(tmp_path, suites=("spatial",), tasks=(0,), num_envs=3, envs_per_task=3, groups=1, workers=1)
    assert pol.resets == [[0, 1, 2], [1], [2], [2], [0]]
    assert s["per_task"][0]["episodes"] == 7
    assert s["env_steps"] == 3 * 24 and s["live_env_steps"] == 12 * 3 + 3 + 4 + 2 + 3
    assert s["env_utilisation"] == pytest.approx(48 / 72)


def test_reset_rows_are_batch_rows_of_the_group(tmp_path):
    # two lanes of 2 in one group: the second lane's slots are rows 2, 3 of the group's batch
    s, pol = run(tmp_path, suites=("spatial",), tasks=(0, 1), num_envs=4, envs_per_task=2, groups=1, workers=1)
    assert sorted(pol.resets[:2]) == [[0, 1], [2, 3]]
    assert all(set(r) <= {0, 1} or set(r) <= {2, 3} for r in pol.resets)
    assert sum(len(r) for r in pol.resets) == 2 * 7      # one reset per episode (no padding: 7 > 2)


def test_random_policy_runs_without_checkpoint(tmp_path):
    cfg = EvalConfig(out=str(tmp_path / "r"), policy="random", suites=("spatial",), tasks=(0, 1), episodes=5,
                     num_envs=4, envs_per_task=2, workers=2, progress=False)
    a = run_evaluation(cfg, env_factory=FakeEnvFactory(max_steps=12))
    b = run_evaluation(cfg.replace(out=str(tmp_path / "r2"), workers=1), env_factory=FakeEnvFactory(max_steps=12))
    assert [r["successes"] for r in a["per_task"]] == [r["successes"] for r in b["per_task"]]
    assert all(r["episodes"] == 5 for r in a["per_task"]) and a["latency"] == {}
