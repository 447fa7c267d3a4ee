"""Recipe `--train-budget-s`: an invocation trains at most that long and then finishes the train stage at the
checkpoint reached (an early stop the user asks for); the invocation's own time limit still leaves the stage
resumable. The train loop is replaced by a fake that records the deadline it was given and 'saves' a step."""

import os
import time

import pytest

from dynin_jax.recipes import stage_train
from dynin_jax.recipes.libero import Recipe, load_config

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


class _FakeLoop:
    def __init__(self):
        self.deadlines = []

    def run(self, cfg, workdir):
        self.deadlines.append(cfg.run.deadline_unix)
        return {"loss": 1.0}


class _FakeCheckpointer:
    step = None

    def __init__(self, path):
        pass

    def latest_step(self):
        return _FakeCheckpointer.step

    def close(self):
        pass


@pytest.fixture
def fake_train(monkeypatch):
    import dynin_jax.io.checkpoint as ck_mod
    import dynin_jax.train.loop as loop_mod

    def install(step):
        loop = _FakeLoop()
        _FakeCheckpointer.step = step
        monkeypatch.setattr(loop_mod, "run", loop.run)
        monkeypatch.setattr(ck_mod, "Checkpointer", _FakeCheckpointer)
        return loop
    return install


def _recipe(tmp_path, **kw):
    cfg = load_config(os.path.join(ROOT, "configs", "libero_small.py") + ":tiny")
    return Recipe(cfg, str(tmp_path), **kw)


def test_budget_finishes_the_stage_at_the_step_reached(tmp_path, fake_train):
    loop = fake_train(step=5)  # of max_steps 8
    r = _recipe(tmp_path, time_limit_s=3600.0, train_budget_s=60.0)
    t = time.time()
    done, summary, outs = r.stage_train()
    assert done and summary["step"] == 5 and "step 5 of 8" in summary["stopped_early"]
    assert "train budget" in r.notes["train"] and outs[0].endswith(os.path.join("checkpoints", "5"))
    assert t + 55.0 < loop.deadlines[0] < time.time() + 60.0 + 1e-3  # the budget, not the hour, is the deadline


def test_time_limit_before_the_budget_leaves_the_stage_resumable(tmp_path, fake_train):
    loop = fake_train(step=5)
    r = _recipe(tmp_path, time_limit_s=100.0, train_budget_s=600.0)
    done, summary, _ = r.stage_train()
    assert not done and summary == {} and "time limit" in r.notes["train"]
    assert loop.deadlines[0] < time.time() + 100.0 - stage_train.TRAIN_MARGIN_S + 1e-3


def test_no_budget_trains_to_max_steps(tmp_path, fake_train):
    fake_train(step=5)
    r = _recipe(tmp_path)
    done, _, _ = r.stage_train()
    assert not done and "step 5 of 8" in r.notes["train"]
    fake_train(step=8)
    done, summary, _ = r.stage_train()
    assert done and summary["step"] == 8 and "stopped_early" not in summary


def test_negative_budget_is_an_error(tmp_path):
    with pytest.raises(ValueError, match="train_budget_s"):
        _recipe(tmp_path, train_budget_s=-1.0)


def test_a_fitted_run_finishes_the_stage_at_its_fitted_horizon(tmp_path, fake_train, monkeypatch):
    """train.run.fit_steps_to_s: the loop chose 30 updates (its config.json says so); the stage is done at step 30,
    not 'incomplete at step 30 of the 1000 the recipe config names' (the first GPU run of the fast recipe)."""
    import json

    import dynin_jax.train.loop as loop_mod
    loop = fake_train(step=30)

    def fitted_run(cfg, workdir):
        d = cfg.to_dict()
        d["optim"]["total_steps"] = d["run"]["max_steps"] = 30
        d["run"]["fit_steps_to_s"] = 0.0
        os.makedirs(workdir, exist_ok=True)
        with open(os.path.join(workdir, "config.json"), "w") as f:
            json.dump(d, f)
        return loop.run(cfg, workdir)
    monkeypatch.setattr(loop_mod, "run", fitted_run)
    cfg = load_config(os.path.join(ROOT, "configs", "libero_small.py") + ":tiny")
    cfg["train"]["optim"].update(warmup_steps=25, total_steps=1000)
    cfg["train"]["run"].update(max_steps=1000, fit_steps_to_s=100.0)
    done, summary, outs = Recipe(cfg, str(tmp_path)).stage_train()
    assert done and summary["step"] == 30 and "stopped_early" not in summary
    assert outs[0].endswith(os.path.join("checkpoints", "30"))
