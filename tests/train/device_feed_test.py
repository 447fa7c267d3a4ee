"""data.feed='device': the accelerator-resident feed gives the host feed's batches for the same seed (tokens,
goal-dropout masks, action targets), on the 8-device test mesh, and training on it gives the same losses."""

import jax
import numpy as np
import pytest

from dynin_jax.objectives import Objective, ObjectiveSchedule, make_layouts
from dynin_jax.train import config as config_lib
from dynin_jax.train import sharding as sh
from dynin_jax.train.data_feed import GoalDropoutFeed, build_feed
from dynin_jax.train.device_feed import DeviceFeed
from dynin_jax.train.loop import Trainer

from config_test import load_stage1


def _config(feed, **objectives):
    d = load_stage1("tiny")
    d["data"].update(num_episodes=6, episode_steps=8, batch_size=8, feed=feed)
    d["layout"].update(po_goal=True)
    d["objectives"].update(po_goal_dropout=0.5, **objectives)
    return config_lib.from_dict(d)


@pytest.fixture(scope="module")
def feeds():
    mesh = sh.make_mesh(config_lib.MeshSection())
    host_cfg, dev_cfg = _config("host"), _config("device")
    layouts = make_layouts(host_cfg.layout)
    return build_feed(host_cfg, layouts, mesh), build_feed(dev_cfg, layouts, mesh), mesh, host_cfg


def test_device_batches_equal_the_host_feeds(feeds):
    host, dev, mesh, cfg = feeds
    assert isinstance(host, GoalDropoutFeed) and isinstance(dev, DeviceFeed)
    schedule = ObjectiveSchedule(cfg.objectives.exposure, cfg.objectives.requests_per_step)
    masked = 0
    for n in range(6):
        for r, obj in enumerate(schedule.at(n)):
            want = host.batch(obj, n, r)
            got = dev.batch(obj, n, r)
            assert got["tokens"].sharding.is_equivalent_to(sh.batch_sharding(mesh), 2)
            for k in ("tokens", "action_norm", "action_norm_valid"):
                np.testing.assert_array_equal(np.asarray(got[k]), want[k], err_msg=f"{obj} {n}/{r} {k}")
            if want["attn_mask"].all():  # nothing hidden: the trainer sends no mask at all
                assert "attn_mask" not in got
            else:
                masked += 1
                np.testing.assert_array_equal(np.asarray(got["attn_mask"]), want["attn_mask"])
    assert masked > 0  # goal dropout 0.5 hid some PO goals
    assert dev.action_stats.keys() == host.action_stats.keys()


def test_training_on_the_device_feed_gives_the_host_losses(tmp_path):
    losses = {}
    for feed in ("host", "device"):  # PO only (goal dropout on): one program per feed, the same one
        trainer = Trainer(_config(feed, exposure={"po": 1.0}, requests_per_step=2), str(tmp_path / feed))
        state = trainer.init_state(jax.random.key(0))
        out = []
        for _ in range(2):
            state, m = trainer.train_step(state)
            out.append({k: float(np.mean(v)) for k, v in m.items() if k.endswith("/loss")})
        losses[feed] = out
    assert losses["host"] == losses["device"]


def test_an_oversized_bank_is_refused(feeds):
    _, dev, mesh, cfg = feeds
    with pytest.raises(ValueError, match="data.feed='host'"):
        DeviceFeed(dev.bank, dev.layouts, mesh, global_batch=8, seed=0, max_bytes=1)
