"""data/token_cache.py (data.vision_token_cache): precomputed frame tokens give exactly the batches of
the uncached encoder; misses go to the fallback."""

import os

import numpy as np
import pytest

from dynin_jax.data.token_cache import CachedEncoder, build_token_cache, image_keys
from dynin_jax.recipes.libero import Recipe, load_config
from dynin_jax.tokenizers.vision import ColorGridTokenizer
from dynin_jax.tokens import TokenSpace

from recipe_resume_test import _fake_collect_task  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
CFG = os.path.join(ROOT, "configs", "libero_small.py")


def test_cached_batches_equal_uncached(tmp_path, monkeypatch):
    import dynin_jax.envs.mjx_libero.collect as collect_mod
    from dynin_jax.objectives import ObjectiveSchedule, make_layouts
    from dynin_jax.train import config as config_lib
    from dynin_jax.train.data_feed import build_feed
    monkeypatch.setattr(collect_mod, "collect_task", _fake_collect_task)
    cfg = load_config(CFG + ":tiny")
    cfg["collect"].update(episodes_per_task=4, heldout_per_task=1, tasks="0,1")
    r = Recipe(cfg, str(tmp_path))
    r.run(stages=["collect"])
    grid = ColorGridTokenizer(TokenSpace.tiny(), patch=8)
    calls = []

    def encode(x):
        calls.append(len(x))
        return grid.encode(x)
    path = str(tmp_path / "cache.npz")
    info = build_token_cache(r.train_paths(), encode, image_size=32, out_path=path, batch=16, threads=2)
    assert info["frames"] == sum(calls) and max(calls) <= 16
    tc = r.train_config()
    layouts = make_layouts(config_lib.from_dict(tc).layout)
    plain = build_feed(config_lib.from_dict(tc), layouts)
    cached = build_feed(config_lib.from_dict({**tc, "data": {**tc["data"], "vision_token_cache": path}}), layouts)
    sched = ObjectiveSchedule(tc["objectives"]["exposure"], tc["objectives"]["requests_per_step"])
    for n in range(3):
        for k, obj in enumerate(sched.at(n)):
            a, b = plain.batch(obj, n, k), cached.batch(obj, n, k)
            np.testing.assert_array_equal(a["tokens"], b["tokens"])
            np.testing.assert_array_equal(a["attn_mask"], b["attn_mask"])


def test_misses_use_the_fallback(tmp_path):
    rng = np.random.default_rng(0)
    imgs = rng.integers(0, 255, (5, 16, 16, 3), dtype=np.uint8)
    keys = image_keys(imgs)
    assert len(set(keys.tolist())) == 5 and image_keys(imgs[:1])[0] == keys[0]
    path = str(tmp_path / "c.npz")
    order = np.argsort(keys[:3])
    np.savez(path, keys=keys[:3][order], tokens=np.arange(3, dtype=np.int32)[order, None] * np.ones((1, 4), np.int32),
             meta="{}")
    enc = CachedEncoder(path, fallback=lambda x: np.full((len(x), 4), -1, np.int32))
    out = enc(imgs)
    np.testing.assert_array_equal(out[:, 0], [0, 1, 2, -1, -1])
    assert (enc.hits, enc.misses) == (3, 2)
    with pytest.raises(KeyError, match="not in the vision token cache"):
        CachedEncoder(path)(imgs)
