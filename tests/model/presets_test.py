"""Preset sizes: `8b` is exactly LLaDA-8B (upstream_architecture.md §1.1-1.2); all built abstractly."""

import dataclasses

import pytest
from flax import nnx

from dynin_jax.model import PRESETS, ModelConfig, abstract_params, count_params, param_logical_axes

V8 = 139520  # SPEC §2 token space total


def test_8b_abstract_shapes_are_llada():
    cfg = ModelConfig.preset("8b", V8)
    _, params = abstract_params(cfg)  # nnx.eval_shape: ShapeDtypeStructs only
    shapes = {}
    for path, leaf in nnx.to_flat_state(params):
        assert not hasattr(leaf.get_value(), "addressable_shards"), "abstract_params allocated memory"
        shapes["/".join(map(str, path))] = tuple(leaf.get_value().shape)
    assert shapes == {
        "wte/embedding": (V8, 4096), "blocks/attn_norm/scale": (32, 4096),
        "blocks/q_proj/kernel": (32, 4096, 4096), "blocks/k_proj/kernel": (32, 4096, 4096),
        "blocks/v_proj/kernel": (32, 4096, 4096), "blocks/attn_out/kernel": (32, 4096, 4096),
        "blocks/ff_norm/scale": (32, 4096), "blocks/ff_proj/kernel": (32, 4096, 12288),
        "blocks/up_proj/kernel": (32, 4096, 12288), "blocks/ff_out/kernel": (32, 12288, 4096),
        "ln_f/scale": (4096,), "head/kernel": (4096, V8)}
    n = count_params(params)
    print(f"8b params at vocab {V8}: {n:,}")
    assert cfg.params_per_layer() == 218_112_000  # upstream §1.1
    assert n == cfg.num_params() == 32 * 218_112_000 + 2 * V8 * 4096 + 4096 == 8_122_535_936
    assert len(param_logical_axes(params)) == 4


def test_8b_upstream_totals():
    # upstream §1.1: 8.016 B @126464, 8.083 B @134656, 8.116 B @138752
    for vocab, billions in [(126464, 8.016), (134656, 8.083), (138752, 8.116)]:
        assert round(ModelConfig.b8(vocab).num_params() / 1e9, 3) == billions


@pytest.mark.parametrize("name,vocab,lo,hi,non_embedding", [
    ("tiny", 800, 1e6, 5e6, False),      # with the tiny token space
    ("mini", 800, 10e6, 13e6, True),     # between tiny and small, for LIBERO from scratch
    ("base", 800, 25e6, 30e6, True),
    ("small", 800, 80e6, 120e6, True),   # backbone ~100M (embeddings scale with the token space)
    ("1b", V8, 0.9e9, 1.2e9, True),
])
def test_preset_sizes(name, vocab, lo, hi, non_embedding):
    cfg = ModelConfig.preset(name, vocab)
    n = cfg.num_params(include_embeddings=not non_embedding)
    print(f"{name}: {n:,} params ({'non-embedding' if non_embedding else 'total'}); "
          f"total at vocab {vocab}: {cfg.num_params():,}")
    assert lo <= n <= hi
    _, params = abstract_params(cfg)
    assert count_params(params) == cfg.num_params()


def test_presets_differ_only_in_sizes():
    sizes = {"d_model", "n_layers", "n_heads", "head_dim", "mlp_hidden"}
    cfgs = [ModelConfig.preset(n, 1000) for n in PRESETS]
    assert PRESETS == ("tiny", "mini", "base", "small", "1b", "8b")
    for f in dataclasses.fields(ModelConfig):
        if f.name not in sizes:
            assert len({getattr(c, f.name) for c in cfgs}) == 1, f.name
    assert ModelConfig.tiny(1000) == cfgs[0] and ModelConfig.small(1000) == cfgs[3]
    assert ModelConfig.b1(1000) == cfgs[4] and ModelConfig.b8(1000) == cfgs[5]
    assert ModelConfig.b8(1000, dtype="bfloat16").dtype == "bfloat16"
