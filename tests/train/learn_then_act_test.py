"""Training and inference agree end to end: the tiny model, trained Policy-only on 16 generated reach chunks
(train/loop.py, Orbax checkpoint), is loaded by `Policy.load` and decodes, from all-[MASK] action spans, the chunks
it was trained on with under 0.4 x the error of the best constant (the per-channel mean); measured ~0.3, and ~0.5
when the same checkpoint sees the chunks' images in shuffled order. A mismatch between the trainer's sample layout
and the policy's query (token offsets, normalization, time-major order, image tokens, instruction bytes) leaves the
decoded actions near that constant."""

import os

import numpy as np
import pytest

from dynin_jax.data.synthetic import generate_dataset
from dynin_jax.inference import DecodeSettings
from dynin_jax.inference.policy import Policy
from dynin_jax.recipes.libero import load_config
from dynin_jax.tokenizers.action import normalize_with_stats
from dynin_jax.train import config as config_lib
from dynin_jax.train.loop import run

ROOT = os.path.join(os.path.dirname(__file__), "..", "..")
EPISODES, STEPS, H = 4, 8, 5


def _config(max_steps):
    d = load_config(os.path.join(ROOT, "configs", "stage1_oxe.py") + ":tiny,data=synthetic")
    d.pop("config_spec")
    d["data"].update(num_episodes=EPISODES, episode_steps=STEPS)
    d["objectives"].update(exposure={"po": 1.0}, lambdas={"po": 1.0}, requests_per_step=1, bin_mae_beta=0.0)
    d["optim"].update(total_steps=max_steps, warmup_steps=5, accum_steps=1, peak_lr=3e-3)
    d["run"].update(max_steps=max_steps, save_every=max_steps, log_every=50, progress=False, tensorboard=False)
    return config_lib.from_dict(d)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    cfg = _config(300)
    wd = str(tmp_path_factory.mktemp("learn"))
    run(cfg, wd)
    eps = generate_dataset(cfg.data.seed, EPISODES, image_size=cfg.data.image_size, num_steps=STEPS)
    chunks = [(e.images[t], e.instruction, np.asarray(e.actions[t:t + H], np.float32))
              for e in eps for t in range(STEPS - H + 1)]
    return os.path.join(wd, "checkpoints"), chunks


@pytest.mark.parametrize("decode", ["bl35", "bl7"])
def test_trained_policy_reproduces_its_training_chunks(trained, decode):
    ckpt, chunks = trained
    policy = Policy.load(ckpt, composition="action_only", decode=DecodeSettings.preset(decode))
    images = np.stack([c[0] for c in chunks])
    pred = policy.act(images, [c[1] for c in chunks])
    assert pred.shape == (len(chunks), H, 7)
    norm = lambda a: normalize_with_stats(a, policy.stats)  # noqa: E731 - [-1, 1] per channel
    gt = np.stack([norm(c[2]) for c in chunks])
    err = np.abs(np.stack([norm(p) for p in pred]) - gt)
    constant = np.abs(gt - gt.mean(0, keepdims=True))
    moving = constant.mean((0, 1)) > 0.05  # the channels the reach task drives (x, y, gripper)
    assert moving.sum() == 3
    assert err[..., moving].mean() < 0.4 * constant[..., moving].mean(), (err.mean((0, 1)), constant.mean((0, 1)))
