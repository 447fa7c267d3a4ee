"""SampleBank (train/sample_bank.py): every example serialized once; each row equals `objectives.serialize` of the same example, and
`rows(rng)` names the examples `ExampleSampler.sample` draws with the same generator. Also the shard loader
behind data.feed='device': its episodes give the Grain pipeline's samples."""

import dataclasses

import numpy as np
import pytest

from dynin_jax.data.pipeline import build_pipeline
from dynin_jax.data.rotation import SampleRef
from dynin_jax.train.sample_bank import SampleBank
from dynin_jax.data.samples import ExampleSampler, compute_action_stats, proprio_spec, tokenize_episode
from dynin_jax.data.shard_episodes import load_tokenized_episodes
from dynin_jax.data.synthetic import generate_dataset
from dynin_jax.data.synthetic_oxe import SYNTHETIC_SOURCES, ensure_synthetic_shards
from dynin_jax.objectives import LayoutConfig, Objective, make_layouts, serialize
from dynin_jax.tokenizers.sensor import tokenize_sensor
from dynin_jax.tokenizers.text import ByteTokenizer
from dynin_jax.tokenizers.vision import ColorGridTokenizer
from dynin_jax.tokens import TokenSpace

SPACE = TokenSpace.tiny()
H = 3


def _sampler(num_episodes=5, steps=7, proprio=False):
    eps = generate_dataset(4, num_episodes, image_size=16, num_steps=steps)
    grid, text = ColorGridTokenizer(SPACE, patch=8), ByteTokenizer(SPACE)
    tok = [tokenize_episode(e, grid.encode, text.encode) for e in eps]
    return ExampleSampler(tok, compute_action_stats(eps), SPACE, 32, H, 3,
                          proprio_spec(tok, 16) if proprio else None)


@pytest.mark.parametrize("po_goal,proprio", [(False, False), (True, False), (True, True)])
def test_every_row_is_the_serialized_example(po_goal, proprio):
    sampler = _sampler(proprio=proprio)
    layouts = make_layouts(LayoutConfig(image_tokens=4, instruction_len=48, action_len=H * 7, tu_frames=3,
                                        po_goal=po_goal, sensor_lens=(3,) if proprio else ()))
    if proprio:  # the window holds the robot state of the chunk's first frame, binned by the spec
        ex = sampler.example("po", 2, 1)
        np.testing.assert_array_equal(ex["sensor0"], tokenize_sensor(sampler.episodes[2].proprio[1][None],
                                                                     sampler.proprio, SPACE))
        assert (ex["sensor0"] >= SPACE.sensor_starts[0]).all() and (ex["sensor0"] < SPACE.sensor_starts[0] + 16).all()
    bank = SampleBank.build(sampler, layouts)
    for obj, layout in layouts.items():
        o = obj.value
        per_start = o in ("po", "wm")
        expected_rows = sum(sampler.num_starts(e) if per_start else 1 for e in range(5))
        assert bank.tokens[o].shape == (expected_rows, layout.length)
        for e in range(5):
            for t in range(sampler.num_starts(e) if per_start else 1):
                ex = sampler.example(o, e, t)
                ref = serialize(obj, ex, layout, SPACE, num_bins=32)
                row = bank.row(o, e, t)
                np.testing.assert_array_equal(bank.tokens[o][row], ref.tokens, err_msg=f"{o} episode {e} t {t}")
                if o == "po":
                    np.testing.assert_allclose(bank.action_norm[o][row], ref.action_norm, rtol=0, atol=1e-7)


def test_rows_follow_the_samplers_draws():
    sampler = _sampler()
    bank = SampleBank.build(sampler, make_layouts(LayoutConfig(image_tokens=4, instruction_len=48, action_len=21)))
    for o in ("po", "wm", "gp", "tu"):
        rows = bank.rows(o, np.random.default_rng([7, 1]), 16)
        rng = np.random.default_rng([7, 1])
        for r in rows:  # sample() with the same generator gives the row's example
            ex = sampler.sample(o, rng)
            e = int(np.searchsorted(bank.starts[o], r, side="right") - 1)
            t = int(r - bank.starts[o][e])
            np.testing.assert_array_equal(ex["instruction"], sampler.episodes[e].instruction)
            np.testing.assert_array_equal(ex.get("image", ex.get("frames")),
                                          sampler.example(o, e, t).get("image", sampler.example(o, e, t).get("frames")))


def test_a_layout_span_the_sampler_lacks_is_named():
    sampler = _sampler()  # no proprio spec: nothing fills the sensor window
    layouts = make_layouts(LayoutConfig(image_tokens=4, instruction_len=48, action_len=21, sensor_lens=(2,)))
    with pytest.raises(ValueError, match="span 'sensor0'.*proprio_bins"):
        SampleBank.build(sampler, {Objective.PO: layouts[Objective.PO]})


def test_proprio_needs_episodes_that_carry_it():
    sampler = _sampler()
    eps = [dataclasses.replace(e, proprio=None) if i == 3 else e for i, e in enumerate(sampler.episodes)]
    with pytest.raises(ValueError, match=r"episodes \[3\] carry no proprio"):
        proprio_spec(eps, 16)


def test_shard_episodes_give_the_pipelines_samples(tmp_path):
    root = str(tmp_path / "oxe")
    ensure_synthetic_shards(root, num_episodes=8, image_size=16, num_steps=8, seed=5)
    grid, text = ColorGridTokenizer(SPACE, patch=8), ByteTokenizer(SPACE)
    mixture = {s: 1.0 for s in SYNTHETIC_SOURCES}
    eps, stats = load_tokenized_episodes(root, mixture, encode_images=grid.encode, encode_text=text.encode,
                                         image_size=16, cameras=("primary", "wrist"), threads=3)
    pipe = build_pipeline(root, mixture, encode_images=grid.encode, encode_text=text.encode, space=SPACE, num_bins=32,
                          horizon=H, tu_frames=2, image_size=16, ranks=[0], num_ranks=1, per_rank_batch=1, seed=0,
                          request_fn=lambda k: ("po", k), cameras=("primary", "wrist"))
    sampler = ExampleSampler(eps, stats, SPACE, 32, H, 2)
    assert sum(len(s.steps) for s in pipe.builder.sources) == len(eps) == 8
    i = 0
    for si, src in enumerate(pipe.builder.sources):  # episodes come source by source, shard by shard
        for e in range(len(src.steps)):
            assert eps[i].source == src.name and eps[i].image_tokens.shape[0] == src.steps[e]
            for o, t in (("po", 0), ("po", sampler.num_starts(i) - 1), ("wm", 1), ("gp", 0), ("tu", 0)):
                ours = sampler.example(o, i, t)
                theirs = pipe.builder.build(o, SampleRef(si, e, t), np.random.default_rng(0))
                for k in theirs:
                    np.testing.assert_array_equal(ours[k], theirs[k], err_msg=f"{src.name} episode {e} {o} {k}")
            i += 1
