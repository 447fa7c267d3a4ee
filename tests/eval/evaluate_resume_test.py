"""Interrupting an evaluation after k tasks and resuming it gives the same table; finished tasks are not rerun;
results of a different configuration are refused; unreadable task files are rerun."""

import json
import os

import pytest

from dynin_jax.eval import EvalConfig, run_evaluation
from dynin_jax.eval.fakes import FakeEnvFactory, FakePolicy


def cfg(out, **kw):
    base = dict(out=str(out), policy="checkpoint", suites=("spatial", "object"), tasks=(0, 1, 2), episodes=5,
                num_envs=5, envs_per_task=5, groups=1, workers=1, progress=False)
    base.update(kw)
    return EvalConfig(**base)


def table(summary):
    return [(r["suite"], r["task"], r["successes"], r["episodes"], r["mean_steps"], r["evals_per_chunk"])
            for r in summary["per_task"]], summary["per_suite"], summary["macro_average"]


@pytest.mark.parametrize("k", [0, 2, 5])
def test_crash_after_k_tasks_then_resume(tmp_path, k):
    full = run_evaluation(cfg(tmp_path / "full"), env_factory=FakeEnvFactory(), policy=FakePolicy())
    with pytest.raises(RuntimeError, match="simulated crash"):
        run_evaluation(cfg(tmp_path / "cut"), env_factory=FakeEnvFactory(fail_after=k), policy=FakePolicy())
    done = sorted(os.listdir(tmp_path / "cut" / "tasks"))
    assert len([f for f in done if f.endswith(".json")]) == k
    assert not (tmp_path / "cut" / "results.json").exists()
    factory = FakeEnvFactory()
    resumed = run_evaluation(cfg(tmp_path / "cut"), env_factory=factory, policy=FakePolicy())
    assert factory.made == 6 - k          # only unfinished tasks build an env again
    assert resumed["resumed_tasks"] == k
    assert table(resumed) == table(full)


def test_resume_refuses_other_config_and_reruns_broken_files(tmp_path):
    run_evaluation(cfg(tmp_path / "o"), env_factory=FakeEnvFactory(), policy=FakePolicy())
    with pytest.raises(ValueError, match="differs in: episodes"):
        run_evaluation(cfg(tmp_path / "o", episodes=4), env_factory=FakeEnvFactory(), policy=FakePolicy())
    path = tmp_path / "o" / "tasks" / "libero_object__1.json"
    path.write_text('{"key": "trunc')                      # a torn write from another tool
    factory = FakeEnvFactory()
    s = run_evaluation(cfg(tmp_path / "o"), env_factory=factory, policy=FakePolicy())
    assert factory.made == 1 and s["resumed_tasks"] == 5
    assert json.loads(path.read_text())["episodes"][0]["init_id"] == 0
    factory = FakeEnvFactory()
    s = run_evaluation(cfg(tmp_path / "o", episodes=4, overwrite=True), env_factory=factory, policy=FakePolicy())
    assert factory.made == 6 and all(r["episodes"] == 4 for r in s["per_task"])
