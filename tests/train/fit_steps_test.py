"""run.fit_steps_to_s: a fresh run times its first updates inside the warm-up and fits the cosine horizon
(optim.total_steps = run.max_steps) to the time it was given; a resumed run keeps the fitted horizon."""

import json
import os

import pytest

from dynin_jax.io.checkpoint import Checkpointer
from dynin_jax.train import config as config_lib
from dynin_jax.train.config import FIT_UPDATES
from dynin_jax.train.loop import fitted_steps, run

from config_test import load_stage1


def test_fitted_steps():
    assert fitted_steps(100.0, 0.5, 25) == 25 + 190        # 95 % of the time left, at 0.5 s per update
    assert fitted_steps(-3.0, 0.5, 25) == 26                # out of time: one more update
    assert fitted_steps(10.0, 0.0, 25) > 10**9              # no measurable time per update


def _config(**run):
    d = load_stage1("tiny")
    d["data"].update(num_episodes=4, episode_steps=8)
    d["objectives"].update(exposure={"po": 1.0}, requests_per_step=1)
    d["optim"].update(warmup_steps=25, total_steps=100000, accum_steps=1)
    d["run"].update(max_steps=100000, fit_steps_to_s=8.0, keep=10, log_every=10, progress=False,
                    tensorboard=False)
    d["run"].update(run)
    d["mesh"].update(data=1)
    return config_lib.from_dict(d)


@pytest.fixture(scope="module")
def fitted_run(tmp_path_factory):
    wd = tmp_path_factory.mktemp("fit")
    run(_config(), str(wd))
    return wd


def test_a_fitted_run_ends_at_its_horizon_with_quarter_checkpoints(fitted_run):
    tmp_path = fitted_run
    saved = json.load(open(tmp_path / "config.json"))
    total, every = saved["optim"]["total_steps"], saved["run"]["save_every"]
    assert saved["run"]["max_steps"] == total > FIT_UPDATES[1] == 25 and every == -(-total // 4)
    ck = Checkpointer(str(tmp_path / "checkpoints"), keep=10)
    # the quarter points after the fit (how many lie past update 25 depends on this machine's speed), and the end
    assert ck.all_steps() == [s for s in range(FIT_UPDATES[1] + 1, total + 1) if s % every == 0 or s == total]
    assert ck.read_meta(total)["config"]["optim"]["total_steps"] == total
    ck.close()


def test_a_resumed_fitted_run_keeps_its_horizon(fitted_run):
    tmp_path = fitted_run
    fitted = json.load(open(tmp_path / "config.json"))
    assert fitted["run"]["fit_steps_to_s"] == 0.0  # checkpoints store the fixed horizon the run chose
    # a resume (here of the finished run, with a far longer time budget) keeps that horizon: nothing to do
    run(_config(fit_steps_to_s=600.0), str(tmp_path))
    again = json.load(open(tmp_path / "config.json"))
    assert again["optim"]["total_steps"] == fitted["optim"]["total_steps"] == again["run"]["max_steps"]
    ck = Checkpointer(str(tmp_path / "checkpoints"), keep=10)
    assert ck.latest_step() == fitted["optim"]["total_steps"]
    ck.close()


def test_a_run_stopped_before_fitting_fits_when_resumed(tmp_path):
    import time
    run(_config(deadline_unix=time.time()), str(tmp_path))  # stops after its first update, before fitting
    ck = Checkpointer(str(tmp_path / "checkpoints"), keep=10)
    assert ck.all_steps() == [1] and ck.read_meta(1)["config"]["run"]["fit_steps_to_s"] == 8.0
    ck.close()
    run(_config(), str(tmp_path))
    cfg = json.load(open(tmp_path / "config.json"))
    assert cfg["run"]["fit_steps_to_s"] == 0.0 and cfg["optim"]["total_steps"] < 100000


def test_fitting_needs_a_warmup_that_covers_the_timed_updates():
    d = _config().to_dict()
    d["optim"]["warmup_steps"] = 10
    with pytest.raises(ValueError, match="optim.warmup_steps=10 must be >= 25"):
        config_lib.from_dict(d)
