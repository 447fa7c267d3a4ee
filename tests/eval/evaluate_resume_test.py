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


@pytest.mark.parametrize("remote", [True, False])
def test_deadline_stops_starting_tasks_and_a_rerun_finishes(tmp_path, monkeypatch, remote):
    """Past cfg.deadline_unix no task starts; tasks in flight finish and are stored; the result says how many
    are left and writes no table; a rerun without the deadline gives the same table as an uncut run."""
    import time

    from dynin_jax.eval import runner
    kw = {} if remote else {"policy": "random"}
    pol = (lambda: FakePolicy()) if remote else (lambda: None)
    full = run_evaluation(cfg(tmp_path / "full", **kw), env_factory=FakeEnvFactory(), policy=pol())
    finished = []
    real_past = runner._past
    # the clock "passes" the deadline once two tasks are stored (the test does not depend on timing)
    monkeypatch.setattr(runner, "_past", lambda d: real_past(d) or (d > 0 and len(finished) >= 2))
    cut = run_evaluation(cfg(tmp_path / "cut", deadline_unix=time.time() + 3600, **kw), env_factory=FakeEnvFactory(),
                         policy=pol(), on_unit_done=lambda u, r: finished.append(u.key))
    assert cut["incomplete"] and cut["tasks_total"] == 6
    assert cut["tasks_done"] == len(finished) and 2 <= len(finished) < 6   # one lane: 2, the one in flight ends
    assert not (tmp_path / "cut" / "results.json").exists()
    monkeypatch.setattr(runner, "_past", real_past)
    factory = FakeEnvFactory()
    resumed = run_evaluation(cfg(tmp_path / "cut", **kw), env_factory=factory, policy=pol())
    assert factory.made == 6 - len(finished) and table(resumed) == table(full)


def test_cli_time_limit_exit_code(tmp_path, capsys):
    from dynin_jax.eval import cli
    rc = cli.main(["--env", "mjx_libero", "--policy", "random", "--suites", "spatial", "--tasks", "0", "--episodes", "2",
                   "--out", str(tmp_path), "--time-limit-s", "1e-9", "--no-progress"],
                  env_factory=FakeEnvFactory())
    assert rc == 3
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["incomplete"] and out["tasks_done"] == 0 and out["tasks_total"] == 1
