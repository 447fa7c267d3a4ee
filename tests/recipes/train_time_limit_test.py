"""run.time_limit_s and run.deadline_unix (train/loop.py): an invocation stops after a save once over time, and the next one
continues from that checkpoint (what the recipe relies on for <= 10-minute device commands)."""

import os
import time

from dynin_jax.io.checkpoint import Checkpointer
from dynin_jax.recipes.libero import load_config
from dynin_jax.train import config as config_lib
from dynin_jax.train.loop import run

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def test_time_limit_stops_after_a_save_and_resumes(tmp_path):
    d = load_config(os.path.join(ROOT, "configs", "stage1_oxe.py") + ":tiny,data=synthetic")
    d.pop("config_spec")
    d["data"].update(num_episodes=8, episode_steps=8)
    d["optim"].update(total_steps=3, warmup_steps=1, accum_steps=1)
    d["run"].update(max_steps=3, save_every=100, log_every=1, progress=False, tensorboard=False,
                    time_limit_s=1e-6)
    run(config_lib.from_dict(d), str(tmp_path))
    ck = Checkpointer(str(tmp_path / "checkpoints"))
    assert ck.latest_step() == 1  # saved although save_every=100
    ck.close()
    d["run"].update(time_limit_s=0.0, deadline_unix=time.time() - 1.0)  # a past deadline: one more step, saved
    run(config_lib.from_dict(d), str(tmp_path))
    ck = Checkpointer(str(tmp_path / "checkpoints"))
    assert ck.latest_step() == 2
    ck.close()
    d["run"]["deadline_unix"] = time.time() + 3600.0
    run(config_lib.from_dict(d), str(tmp_path))
    ck = Checkpointer(str(tmp_path / "checkpoints"))
    assert ck.latest_step() == 3
    ck.close()
