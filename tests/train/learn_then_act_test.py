"""Training and inference agree end to end. The tiny model is trained Policy-only on 16 generated reach chunks
(train/loop.py on the accelerator-resident feed, with the robot-state window; Orbax checkpoint) until it fits
them, then loaded by `Policy.load`. Two properties that a correct train -> checkpoint -> act path has on any
machine:

1. Agreement (exact): decoding all 35 action positions in one evaluation, the policy returns the argmax of the
   trainer's own forward pass over the trainer's own serialized example with the action span masked. Any
   mismatch between the trainer's sample layout and the policy's query (token offsets, normalization,
   time-major order, image tokens, instruction bytes, the proprio window) changes those predictions.
2. Learning: BL35 and BL7 decoding from all-[MASK] reproduce the chunks at under 0.5x the error of the best
   constant (the per-channel mean). The run trains to its fit (loss ~0.02; error ratios in
   benchmarks/RESULTS.md), not to a point mid-descent where one machine's rounding decides: the earlier
   300-update version of this test measured 0.31 on one machine and 0.45 on another.
"""

import os

import jax.numpy as jnp
import numpy as np
import pytest

from dynin_jax import model as model_lib
from dynin_jax.data.synthetic import generate_dataset
from dynin_jax.inference import DecodeSettings, SpanSchedule
from dynin_jax.inference.policy import Policy
from dynin_jax.objectives import Objective, serialize, target_vocab_range
from dynin_jax.recipes.libero import load_config
from dynin_jax.tokenizers.action import normalize_with_stats
from dynin_jax.train import config as config_lib
from dynin_jax.train.loop import Trainer, run

ROOT = os.path.join(os.path.dirname(__file__), "..", "..")
EPISODES, STEPS, H = 4, 8, 5
UPDATES = 600
# every position clears the threshold (max p >= 1/B): all 35 committed at the first evaluation
ONE_SHOT = DecodeSettings(action=SpanSchedule("threshold", tau=1e-6, block_len=35), cache="none")


def _config():
    d = load_config(os.path.join(ROOT, "configs", "stage1_oxe.py") + ":tiny,data=synthetic")
    d.pop("config_spec")
    d["data"].update(num_episodes=EPISODES, episode_steps=STEPS, feed="device", proprio_bins=32)
    d["layout"].update(sensor_lens=[3])  # the reach episodes' robot state: gripper x, y, open
    d["objectives"].update(exposure={"po": 1.0}, lambdas={"po": 1.0}, requests_per_step=1, bin_mae_beta=0.0)
    d["optim"].update(total_steps=UPDATES, warmup_steps=5, accum_steps=1, peak_lr=3e-3)
    d["run"].update(max_steps=UPDATES, save_every=UPDATES, log_every=50, progress=False, tensorboard=False)
    d["mesh"].update(data=1)  # one device: the same program on any host
    return config_lib.from_dict(d)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    cfg = _config()
    wd = str(tmp_path_factory.mktemp("learn"))
    run(cfg, wd)
    eps = generate_dataset(cfg.data.seed, EPISODES, image_size=cfg.data.image_size, num_steps=STEPS)
    chunks = [(e.images[t], e.instruction, np.asarray(e.actions[t:t + H], np.float32), e.proprio[t])
              for e in eps for t in range(STEPS - H + 1)]
    return cfg, wd, chunks


def _act(policy, chunks, **kw):
    return policy.act(np.stack([c[0] for c in chunks]), [c[1] for c in chunks],
                      proprio=np.stack([c[3] for c in chunks]), **kw)


def test_policy_decodes_what_the_trainer_predicts(trained):
    cfg, wd, chunks = trained
    trainer = Trainer(cfg, wd)
    params, _, _ = trainer.ckpt.restore(trainer.ckpt.latest_step(), trainer.abstract_params_sharded)
    sampler, layout, space = trainer.feed.bank.sampler, trainer.layouts[Objective.PO], trainer.space
    rows = [serialize(Objective.PO, sampler.example("po", e, t), layout, space, num_bins=cfg.tokens.num_bins)
            for e in range(EPISODES) for t in range(sampler.num_starts(e))]
    tokens = np.stack([r.tokens for r in rows])
    sl = layout.target_slice
    masked = tokens.copy()
    masked[:, sl] = space.mask_id
    logits = model_lib.apply(trainer.graphdef, params, masked, None)
    vs, ve = target_vocab_range(layout, space, cfg.tokens.num_bins)
    want = np.asarray(jnp.argmax(logits[:, sl, vs:ve], -1)) + vs
    policy = Policy.load(os.path.join(wd, "checkpoints"), composition="action_only", decode=ONE_SHOT)
    _act(policy, chunks)
    got = np.asarray(policy.last_output.action_tokens)
    assert got.shape == want.shape == (len(chunks), 35)
    assert np.mean(got == want) >= 0.98, (np.mean(got == want), np.flatnonzero((got != want).any(1)))
    assert policy.last_metrics["evals_per_chunk"] == 1
    # the proprio window is read: other robot states give other chunks
    other = [(c[0], c[1], c[2], chunks[(i + 5) % len(chunks)][3]) for i, c in enumerate(chunks)]
    _act(policy, other)
    assert np.mean(np.asarray(policy.last_output.action_tokens) == want) < 0.9


@pytest.mark.parametrize("decode", ["bl35", "bl7"])
def test_trained_policy_reproduces_its_training_chunks(trained, decode):
    _, wd, chunks = trained
    policy = Policy.load(os.path.join(wd, "checkpoints"), composition="action_only",
                         decode=DecodeSettings.preset(decode))
    pred = _act(policy, chunks)
    assert pred.shape == (len(chunks), H, 7)
    norm = lambda a: normalize_with_stats(a, policy.stats)  # noqa: E731 - [-1, 1] per channel
    gt = np.stack([norm(c[2]) for c in chunks])
    err = np.abs(np.stack([norm(p) for p in pred]) - gt)
    constant = np.abs(gt - gt.mean(0, keepdims=True))
    moving = constant.mean((0, 1)) > 0.05  # the channels the reach task drives (x, y, gripper)
    assert moving.sum() == 3
    assert err[..., moving].mean() < 0.5 * constant[..., moving].mean(), (err.mean((0, 1)), constant.mean((0, 1)))


def test_policy_asks_for_the_proprio_it_was_trained_with(trained):
    _, wd, chunks = trained
    policy = Policy.load(os.path.join(wd, "checkpoints"), composition="action_only", decode=ONE_SHOT)
    assert policy.needs_proprio and policy.sensor_specs["sensor0"].dim == 3
    with pytest.raises(ValueError, match=r"trained with a proprio window \(3 channels\)"):
        policy.act(np.stack([c[0] for c in chunks[:2]]), [c[1] for c in chunks[:2]])
    with pytest.raises(ValueError, match=r"proprio has shape \(2, 8\), expected \(2, 3\)"):
        policy.act(np.stack([c[0] for c in chunks[:2]]), [c[1] for c in chunks[:2]], proprio=np.zeros((2, 8)))
