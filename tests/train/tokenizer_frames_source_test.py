"""The `frames` image source: simulator renders split by episode into train and held-out sets."""

import numpy as np
import pytest

from dynin_jax.train.tokenizer.image_sources import heldout_images, load_frames, make_image_source, split_frames


def _write(tmp_path, n_eps=20, per_ep=3, size=8):
    # frame value encodes its episode so the split can be checked from the pixels alone
    eps = np.repeat(np.arange(n_eps), per_ep)
    images = np.broadcast_to(eps[:, None, None, None].astype(np.uint8), (len(eps), size, size, 3)).copy()
    path = tmp_path / "renders.npz"
    np.savez(path, images=images, episode=eps)
    return str(path)


def test_split_holds_out_whole_episodes(tmp_path):
    path = _write(tmp_path)
    frames, episode = load_frames(path, 8)
    train, held = split_frames(episode, 10)
    assert set(np.unique(episode[held])) == {9, 19}
    assert not set(episode[train]) & set(episode[held])
    assert len(train) + len(held) == len(frames)


def test_source_never_draws_heldout_episodes(tmp_path):
    path = _write(tmp_path)
    src = make_image_source("frames", batch_size=64, image_size=8, frames_path=path, heldout_every=10)
    seen = np.unique(np.concatenate([src(s)[:, 0, 0, 0] for s in range(5)]))
    assert not {9, 19} & set(seen.tolist())
    assert np.array_equal(src(3), src(3))  # a pure function of the step (exact resume)
    held = heldout_images("frames", num=4, image_size=8, frames_path=path, heldout_every=10)
    assert held.shape == (4, 8, 8, 3) and set(np.unique(held)) <= {9, 19}
    assert {9, 19} <= set(np.unique(held).tolist())  # spread over every held-out episode


def test_frames_errors_name_the_problem(tmp_path):
    path = _write(tmp_path)
    with pytest.raises(ValueError, match="data.image_size=16"):
        load_frames(path, 16)
    with pytest.raises(ValueError, match="does not exist"):
        load_frames(str(tmp_path / "missing"), 8)
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no .mcap or .npz"):
        load_frames(str(tmp_path / "empty"), 8)
    few = _write(tmp_path / "empty", n_eps=3)
    with pytest.raises(ValueError, match="heldout_every=10"):
        split_frames(load_frames(few, 8)[1], 10)


def test_config_requires_frames_path():
    from dynin_jax.train.tokenizer.config import DataSection
    with pytest.raises(ValueError, match="frames_path"):
        DataSection(source="frames")
