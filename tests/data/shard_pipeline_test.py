"""The Grain pipeline over MCAP shards and the trainer feed built on it (data.source='mcap')."""

import importlib.util
import os
import sys

import numpy as np
import pytest

from dynin_jax.data.pipeline import build_pipeline
from dynin_jax.data.synthetic_oxe import SYNTHETIC_SOURCES, ensure_synthetic_shards
from dynin_jax.tokenizers.text import ByteTokenizer
from dynin_jax.tokenizers.vision import ColorGridTokenizer
from dynin_jax.tokens import TokenSpace

ROOT = os.path.join(os.path.dirname(__file__), "..", "..")
OBJS = ("po", "wm", "gp", "tu")


def _request(k):
    return OBJS[k % 4], k // 4


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("oxe"))
    ensure_synthetic_shards(root, num_episodes=16, image_size=16, num_steps=10, seed=3)
    return root


def _pipe(root, **kw):
    space = TokenSpace.tiny()
    args = dict(encode_images=ColorGridTokenizer(space, patch=8).encode, encode_text=ByteTokenizer(space).encode,
                space=space, num_bins=32, horizon=3, tu_frames=2, image_size=16, ranks=[0, 1], num_ranks=4,
                per_rank_batch=2, seed=1, request_fn=_request)
    args.update(kw)
    return build_pipeline(root, {s: 1.0 for s in SYNTHETIC_SOURCES}, **args)


def _same(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert x.keys() == y.keys()
        for k in x:
            np.testing.assert_array_equal(x[k], y[k])


def test_synthetic_root_is_idempotent(shards):
    assert ensure_synthetic_shards(shards, num_episodes=16, image_size=16, num_steps=10, seed=3) == shards
    with pytest.raises(ValueError, match="other settings"):
        ensure_synthetic_shards(shards, num_episodes=8, image_size=16, num_steps=10, seed=3)


def test_batches_are_pure_and_the_iterator_matches(shards):
    a, b = _pipe(shards), _pipe(shards)
    it = a.iterator(0)
    got = [next(it) for _ in range(8)]
    for k in (5, 0, 7, 2):  # random access in any order gives the iterator's batches
        _same(b.batch(k), got[k])
    for k in range(8):
        ex = got[k]
        assert len(ex) == 4  # 2 local ranks x 2
        assert {"po": "actions", "wm": "next_image", "gp": "goal_image", "tu": "frames"}[OBJS[k % 4]] in ex[0]


def test_eight_reader_threads_give_the_serial_batches(shards):
    """Grain threads share one builder: one reader per shard (cache of 1: evicted while in use) and one
    rotation stream per (objective, rank); their batches must be the serial ones."""
    threaded = _pipe(shards, threads=8, prefetch=8)
    threaded.builder._readers.size = 1
    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)
    try:
        it = threaded.iterator(0)
        got = [next(it) for _ in range(16)]
    finally:
        sys.setswitchinterval(old)
    serial = _pipe(shards)
    for k in range(16):
        _same(got[k], serial.batch(k))


def test_state_restore_equals_uninterrupted(shards):
    a = _pipe(shards)
    full = [a.next_batch() for _ in range(10)]
    b = _pipe(shards)
    for _ in range(4):
        b.next_batch()
    state = b.get_state()
    assert state == {"next_request": 4}
    c = _pipe(shards)
    c.set_state(state)
    for k in range(4, 10):
        _same(c.next_batch(), full[k])
    c.close()


def test_ranks_of_a_process_read_different_samples(shards):
    p = _pipe(shards, ranks=[0, 1, 2, 3], per_rank_batch=3, num_groups=4)
    refs = p.refs("tu", 0)
    assert [r for r, _, _ in refs] == [0] * 3 + [1] * 3 + [2] * 3 + [3] * 3
    # 4 ranks = 4 lanes: in epoch 0 they visit 4 different groups, whose records share no episode
    assert all(p.stream("tu", r).state(2)["epoch"] == 0 for r in range(4))
    eps = [{(ref.source, ref.episode) for rr, _, ref in refs if rr == r} for r in range(4)]
    assert all(not eps[i] & eps[j] for i in range(4) for j in range(i + 1, 4))


def _load_config(arg):
    spec = importlib.util.spec_from_file_location("stage1", os.path.join(ROOT, "configs", "stage1_oxe.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.get_config(arg).to_dict()


def test_trainer_feed_over_mcap(shards, tmp_path):
    from dynin_jax.objectives import make_layouts
    from dynin_jax.train import config as config_lib
    from dynin_jax.train.data_feed import ShardBatchFeed, build_feed

    d = _load_config("tiny")  # the README's main command: the tiny config goes through the OXE path
    assert d == _load_config("tiny,data=mcap") and d["data"]["source"] == "mcap"
    assert _load_config("tiny,data=synthetic")["data"]["source"] == "synthetic"
    d["data"].update(path=str(tmp_path / "gen"), num_episodes=8, episode_steps=8, batch_size=8)
    cfg = config_lib.from_dict(d)
    layouts = make_layouts(cfg.layout)
    feed = build_feed(cfg, layouts)
    assert isinstance(feed, ShardBatchFeed) and set(feed.action_stats) == set(SYNTHETIC_SOURCES)
    seen = {}
    for n in range(3):
        for r, obj in enumerate(feed.schedule.at(n)):
            b = feed.batch(obj, n, r)
            assert b["tokens"].shape == (8, layouts[obj].length) and b["tokens"].dtype == np.int32
            seen[(n, r)] = b
    again = build_feed(cfg, layouts)  # a fresh feed (as after a restart) gives the same batch
    n, r = 2, 1
    np.testing.assert_array_equal(again.batch(feed.schedule.at(n)[r], n, r)["tokens"], seen[(n, r)]["tokens"])
    other = next(o for o in feed.schedule.objectives if o != feed.schedule.at(0)[0])
    with pytest.raises(ValueError, match="request 0 is"):
        feed.batch(other, 0, 0)
    state = feed.data_state(3)
    assert state["next_request"] == 3 * feed.schedule.requests_per_step and "po" in state


@pytest.mark.slow
def test_worker_processes_give_the_same_batches(shards):
    a = _pipe(shards, workers=2, prefetch=2)
    got = [a.next_batch() for _ in range(6)]
    a.close()
    b = _pipe(shards)
    for k in range(6):
        _same(got[k], b.batch(k))
