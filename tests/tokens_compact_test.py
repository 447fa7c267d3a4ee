"""TokenSpace.compact(): the LIBERO recipe's ids from scratch (bytes, specials, 8192 image codes, action bins,
proprio) round-trip through their tokenizers and the layouts; ids outside the space are refused."""

import numpy as np
import pytest

from dynin_jax.objectives import LayoutConfig, Objective, make_layouts, serialize
from dynin_jax.tokenizers.action import ActionStats, detokenize_with_stats, tokenize_with_stats
from dynin_jax.tokenizers.sensor import SensorSpec, detokenize_sensor, tokenize_sensor
from dynin_jax.tokenizers.text import ByteTokenizer
from dynin_jax.tokens import Modality, TokenSpace

SPACE = TokenSpace.compact()


def test_compact_blocks():
    s = SPACE
    assert s.total == 9344 and s.total % 128 == 0 and TokenSpace.by_name("compact") == s
    assert s.range(Modality.TEXT) == (0, 384) and s.range(Modality.VISION) == (384, 384 + 8192)
    assert s.range(Modality.SPEECH) == (8576, 8576) and s.range(Modality.ACTION) == (8576, 8832)
    assert s.sensor_starts == (8832, 9088)
    assert TokenSpace.from_dict(s.to_dict()) == s


def test_every_recipe_id_round_trips():
    text = ByteTokenizer(SPACE)
    instr = "pick up the black bowl between the plate and the ramekin and place it on the plate"
    assert text.decode(text.encode(instr)) == instr and max(text.encode(instr)) < 256
    for name, i in {**SPACE.special_ids, **SPACE.control_ids}.items():
        assert SPACE.modality_of(i) == Modality.TEXT and i >= 256, name
    codes = np.arange(8192)  # every 13-bit LFQ code
    ids = codes + SPACE.vision_start
    assert all(SPACE.modality_of(int(i)) == Modality.VISION for i in ids[[0, 4095, 8191]])
    assert np.array_equal(ids - SPACE.vision_start, codes)
    stats = ActionStats(low=(-1,) * 6 + (0,), high=(1,) * 6 + (1,))
    bins = np.arange(32)
    centres = (2 * (bins + 0.5) / 32 - 1)
    a = np.stack([np.r_[np.full(6, c), (c + 1) / 2] for c in centres])  # every bin of every channel
    tok = tokenize_with_stats(a, stats, 32, SPACE)
    assert tok.min() == SPACE.action_start and tok.max() == SPACE.action_start + 31
    np.testing.assert_allclose(detokenize_with_stats(tok, stats, 32, SPACE).reshape(a.shape), a, atol=1e-6)
    spec = SensorSpec("proprio", 0, 256, low=(-1,) * 8, high=(1,) * 8)
    x = np.linspace(-1, 1, 8)[None]
    st = tokenize_sensor(x, spec, SPACE)
    assert (st >= SPACE.sensor_starts[0]).all() and (st < SPACE.sensor_starts[0] + 256).all()
    np.testing.assert_allclose(detokenize_sensor(st, spec, SPACE, dim=8), x, atol=2 / 256)


def test_ids_outside_the_space_are_refused():
    layout = make_layouts(LayoutConfig(image_tokens=2, instruction_len=8, action_len=7))[Objective.GP]
    ok = {"image": np.array([400, 401]), "instruction": np.array([65, 66]), "goal_image": np.array([500, 501])}
    serialize("gp", ok, layout, SPACE)
    omni_vision = TokenSpace.dynin_omni().vision_start  # a Dynin-Omni image id: not a compact id
    with pytest.raises(ValueError, match=r"image: id 126464 at position 0 is outside the vision block \[384, 8576\)"):
        serialize("gp", {**ok, "image": np.array([omni_vision, 401])}, layout, SPACE)
    with pytest.raises(ValueError, match="outside the token space"):
        SPACE.modality_of(SPACE.total)
    with pytest.raises(ValueError, match="num_bins=300"):
        SPACE.action_range(300)
