"""from_torch: exact round trip, the trainer's weights-only load, token-row appending, and the
errors for damaged or mismatched inputs (each listing every problem)."""

import json
import os
import weakref

import numpy as np
import pytest

from convert_fixtures import (ACTION_STATS, flat_params, llada_config_json, load_stage1_tiny, make_checkpoint,
                              torch_state, write_hf_dir)
from dynin_jax import model as model_lib
from dynin_jax.convert import from_torch, orbax_io, rows, to_torch, weights_io
from dynin_jax.convert.errors import ConversionError
from dynin_jax.tokens import TokenSpace

SPACE = TokenSpace.tiny()  # text 384, vision 256, speech 32 -> action_start 672, total 800


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny")
    cfg, _, params = make_checkpoint(str(root / "ck"))
    return root, cfg, flat_params(params)


def _read_back(ckpt: str, cfg) -> tuple[dict, dict]:
    d, step = orbax_io.resolve_checkpoint(ckpt)
    reader = orbax_io.ParamReader(d, step, cfg)
    return {k: reader.read(k) for k in reader.stored}, orbax_io.read_meta(d, step)


def test_export_import_round_trip_is_bit_exact(tiny):
    root, cfg, p = tiny
    to_torch.export_checkpoint(str(root / "ck"), str(root / "hf"), dtype="fp32", shard_size="300KB")
    summary = from_torch.import_checkpoint(str(root / "hf"), str(root / "back"))
    assert summary["appended_rows"] == 0 and summary["source_vocab"] == 800 == summary["vocab"]
    back, meta = _read_back(str(root / "back"), cfg)
    assert sorted(back) == sorted(p)
    for k in p:
        assert back[k].dtype == p[k].dtype and np.array_equal(back[k], p[k]), k
    assert meta["token_space"] == SPACE.to_dict() and meta["action_stats"] == ACTION_STATS
    assert meta["model_config"] == orbax_io.model_config_dict(cfg)
    assert meta["config"] == {"data": {"text_tokenizer": "byte"}} and meta["step"] == 0


@pytest.mark.parametrize("chunk_bytes", [None, 40_000])
def test_streamed_import_equals_the_in_memory_leaves_built_one_at_a_time(tiny, tmp_path, monkeypatch,
                                                                         chunk_bytes):
    """The import writes each leaf as it is built; no earlier leaf is alive when the next is built.
    With small storage chunks every kernel is written chunk by chunk and reads back the same."""
    _, cfg, p = tiny
    if chunk_bytes:
        monkeypatch.setattr(orbax_io, "_CHUNK_BYTES", chunk_bytes)
    hf = str(tmp_path / "hf")
    write_hf_dir(hf, torch_state(cfg, p, vocab=SPACE.text_size), llada_config_json(cfg, SPACE.text_size))
    src = weights_io.WeightSource(hf)
    in_memory = from_torch.load_params(src, cfg, SPACE, SPACE.text_size, tied=False, seed=0,
                                       noise_scale=rows.NOISE_SCALE)
    built, alive_at_build = [], []
    real_builders = from_torch.leaf_builders

    def tracked(*args, **kw):
        def wrap(build):
            def run():
                alive_at_build.append(sum(r() is not None for r in built))
                out = build()
                built.append(weakref.ref(out))
                return out
            return run
        return {k: wrap(b) for k, b in real_builders(*args, **kw).items()}

    monkeypatch.setattr(from_torch, "leaf_builders", tracked)
    from_torch.import_checkpoint(hf, str(tmp_path / "out"), token_space="tiny")
    assert len(built) == len(in_memory) and max(alive_at_build) == 0
    back, _ = _read_back(str(tmp_path / "out"), cfg)
    assert sorted(back) == sorted(in_memory)
    for k, want in in_memory.items():
        assert back[k].dtype == want.dtype and np.array_equal(back[k], want), k
    assert os.listdir(tmp_path / "out") == ["0"]  # no temporary or staging files left
    reader = orbax_io.ParamReader(str(tmp_path / "out"), 0, cfg)
    n_chunks = len(list(orbax_io.chunk_regions(reader._open_direct("blocks/ff_out/kernel"))))
    assert (n_chunks == 1) if chunk_bytes is None else (n_chunks > 1)  # a 786 KB leaf
    exported = {}
    for k in in_memory:  # and the exporter's chunk-by-chunk read assembles the same leaves
        exported[k] = np.empty_like(in_memory[k])
        for region, values in reader.chunks(k):
            exported[k][region] = values
        assert np.array_equal(exported[k], in_memory[k]), k


def _fail_mid_write(kind: str, monkeypatch) -> type:
    """Makes the import fail after some leaves are written; returns the exception type to expect."""
    if kind == "read":  # a shard that became unreadable after the up-front check
        real_get = weights_io.WeightSource.get

        def get(self, key):
            if key == "model.transformer.blocks.2.up_proj.weight":
                raise ConversionError(f"cannot read {key}", "the file ended early")
            return real_get(self, key)

        monkeypatch.setattr(weights_io.WeightSource, "get", get)
        return ConversionError
    if kind == "shape":  # a leaf built with the wrong shape
        real_builders = from_torch.leaf_builders

        def builders(*args, **kw):
            out = real_builders(*args, **kw)
            build = out["blocks/up_proj/kernel"]
            out["blocks/up_proj/kernel"] = lambda: build()[..., :-1]
            return out

        monkeypatch.setattr(from_torch, "leaf_builders", builders)
        return ValueError
    real_write = orbax_io._OneLeafAtATime._background_serialize  # "write": the storage write fails

    async def write(self, values, infos, args):
        if "ff_out" in infos[0].name:  # the fourth leaf in Orbax's (sorted) order
            raise OSError("injected: no space left on device")
        return await real_write(self, values, infos, args)

    monkeypatch.setattr(orbax_io._OneLeafAtATime, "_background_serialize", write)
    return OSError


@pytest.mark.parametrize("kind", ["read", "shape", "write"])
def test_failure_mid_write_leaves_no_step_and_no_temporary_files(tiny, tmp_path, monkeypatch, kind):
    from dynin_jax.io.checkpoint import Checkpointer, resolve_weights_path

    _, cfg, p = tiny
    hf, out, fresh = str(tmp_path / "hf"), str(tmp_path / "out"), str(tmp_path / "fresh")
    write_hf_dir(hf, torch_state(cfg, p), llada_config_json(cfg, 800))
    from_torch.import_checkpoint(hf, out, token_space="tiny")
    error = _fail_mid_write(kind, monkeypatch)
    with pytest.raises(error, match="ended early|the model expects|injected"):
        from_torch.import_checkpoint(hf, out, token_space="tiny", step=1)
    assert os.listdir(out) == ["0"] and resolve_weights_path(out) == (os.path.abspath(out), 0)
    ck = Checkpointer(out, keep=10**6)
    assert ck.all_steps() == [0]
    ck.close()
    with pytest.raises(error):
        from_torch.import_checkpoint(hf, fresh, token_space="tiny")
    assert not os.path.exists(fresh)  # made by the failed call: removed with it


def test_trainer_loads_the_imported_weights(tiny, tmp_path):
    from dynin_jax.train import config as config_lib
    from dynin_jax.train.loop import Trainer

    root, cfg, p = tiny
    state = torch_state(cfg, p)
    write_hf_dir(str(tmp_path / "hf"), state, llada_config_json(cfg, 800), shards=1)
    from_torch.import_checkpoint(str(tmp_path / "hf"), str(tmp_path / "imported"), token_space="tiny")
    d = load_stage1_tiny()
    d["run"].update(init_weights_from=str(tmp_path / "imported"), tensorboard=False, progress=False)
    trainer = Trainer(config_lib.from_dict(d), str(tmp_path / "run"))
    loaded = flat_params(trainer.load_weights(str(tmp_path / "imported")))
    for k in p:
        np.testing.assert_array_equal(loaded[k], p[k])


@pytest.mark.parametrize("v_src", [SPACE.text_size, SPACE.action_start])
def test_plain_vocab_import_appends_rows_near_the_mean(tiny, tmp_path, v_src):
    _, cfg, p = tiny
    state = torch_state(cfg, p, vocab=v_src)
    write_hf_dir(str(tmp_path / "hf"), state, llada_config_json(cfg, v_src))
    summary = from_torch.import_checkpoint(str(tmp_path / "hf"), str(tmp_path / "a"), token_space="tiny")
    assert summary["appended_rows"] == SPACE.total - v_src
    back, meta = _read_back(str(tmp_path / "a"), cfg)
    assert meta["import"]["appended_rows"] == [v_src, SPACE.total]
    for name, src_rows in (("wte/embedding", p["wte/embedding"][:v_src]),
                           ("head/kernel", p["head/kernel"].T[:v_src])):
        got = back[name] if name == "wte/embedding" else back[name].T
        assert got.shape == (SPACE.total, cfg.d_model)
        np.testing.assert_array_equal(got[:v_src], src_rows)  # original rows unchanged
        new = got[v_src:].astype(np.float64)
        mean, std = src_rows.mean(0, dtype=np.float64), src_rows.std(0, dtype=np.float64)
        dev = np.abs(new - mean) / std
        assert dev.max() < 6 * rows.NOISE_SCALE       # within 6 sigma of the noise
        # noise is present: E|z| = sqrt(2/pi) for z ~ N(0, 1)
        assert 0.7 * rows.NOISE_SCALE < dev.mean() < 0.9 * rows.NOISE_SCALE
        assert np.abs(new.mean(0) - mean).max() < 0.01 * std.min()
    # wte and the head got independent noise; the import is deterministic
    assert not np.allclose(back["wte/embedding"][v_src:], back["head/kernel"].T[v_src:])
    from_torch.import_checkpoint(str(tmp_path / "hf"), str(tmp_path / "b"), token_space="tiny")
    again, _ = _read_back(str(tmp_path / "b"), cfg)
    np.testing.assert_array_equal(again["wte/embedding"], back["wte/embedding"])


def test_append_token_rows_matches_numpy():
    x = np.random.default_rng(1).normal(size=(20000, 3)).astype(np.float32)  # > one stats block
    mean, std = rows.row_mean_std(x)
    np.testing.assert_allclose(mean, x.astype(np.float64).mean(0), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(std, x.astype(np.float64).std(0), rtol=1e-9)
    out = rows.append_token_rows(x, 20004, seed=3, stream=0)
    z = np.random.default_rng([3, 0]).standard_normal((4, 3))
    np.testing.assert_allclose(out[20000:], (mean + rows.NOISE_SCALE * std * z).astype(np.float32), rtol=1e-6)
    assert rows.append_token_rows(x, 20000) is x
    with pytest.raises(ValueError, match="more than the target"):
        rows.append_token_rows(x, 10)


def test_truncated_safetensors_is_named(tiny, tmp_path):
    _, cfg, p = tiny
    write_hf_dir(str(tmp_path / "hf"), torch_state(cfg, p), llada_config_json(cfg, 800), shards=3)
    shard = tmp_path / "hf" / "model-00002-of-00003.safetensors"
    data = shard.read_bytes()
    shard.write_bytes(data[: len(data) // 2])
    with pytest.raises(ConversionError) as e:
        from_torch.import_checkpoint(str(tmp_path / "hf"), str(tmp_path / "out"), token_space="tiny")
    msg = str(e.value)
    assert "model-00002-of-00003.safetensors" in msg and "truncated" in msg
    assert not (tmp_path / "out").exists()


def test_missing_unexpected_and_misshaped_tensors_in_one_error(tiny, tmp_path):
    _, cfg, p = tiny
    state = torch_state(cfg, p)
    del state["model.transformer.blocks.2.k_proj.weight"]
    state["model.transformer.blocks.0.ff_proj.weight"] = state["model.transformer.blocks.0.ff_proj.weight"][:, :64]
    state["model.transformer.wpe.weight"] = np.zeros((4, 4), np.float32)
    state["video_token_merger.fc1.weight"] = np.zeros((2, 2), np.float32)  # known extra: not an error
    write_hf_dir(str(tmp_path / "hf"), state, llada_config_json(cfg, 800))
    with pytest.raises(ConversionError) as e:
        from_torch.import_checkpoint(str(tmp_path / "hf"), str(tmp_path / "out"), token_space="tiny")
    assert sorted(e.value.problems) == sorted([
        "missing model.transformer.blocks.2.k_proj.weight (128, 128)",
        "unexpected model.transformer.wpe.weight (4, 4)",
        "model.transformer.blocks.0.ff_proj.weight: shape (384, 64), expected (384, 128)"])


def test_optional_extras_are_reported_and_skipped(tiny, tmp_path):
    _, cfg, p = tiny
    state = torch_state(cfg, p)
    state["video_token_merger.fc1.weight"] = np.zeros((2, 2), np.float32)
    state["video_token_merger.norm.bias"] = np.zeros((2,), np.float32)
    write_hf_dir(str(tmp_path / "hf"), state, llada_config_json(cfg, 800), shards=1)
    summary = from_torch.import_checkpoint(str(tmp_path / "hf"), str(tmp_path / "out"), token_space="tiny")
    assert summary["skipped"] == ["video_token_merger.fc1.weight", "video_token_merger.norm.bias"]


def test_config_mismatches(tiny, tmp_path):
    _, cfg, p = tiny
    hf = str(tmp_path / "hf")
    write_hf_dir(hf, torch_state(cfg, p), llada_config_json(cfg, 800), shards=1)
    with pytest.raises(ConversionError, match="config.json gives d_model=128, --preset small has d_model=768"):
        from_torch.import_checkpoint(hf, str(tmp_path / "o1"), token_space="tiny", preset="small")
    # config.json says 5 layers but the file holds 4; d_model disagrees with the tensors too
    with open(os.path.join(hf, "config.json"), "w") as f:
        json.dump(llada_config_json(cfg, 800, n_layers=5), f)
    with pytest.raises(ConversionError) as e:
        from_torch.import_checkpoint(hf, str(tmp_path / "o2"), token_space="tiny")
    assert sum(m.startswith("missing model.transformer.blocks.4.") for m in e.value.problems) == 9
    with open(os.path.join(hf, "config.json"), "w") as f:
        json.dump(llada_config_json(cfg, 800, n_kv_heads=2, block_type="sequential", alibi=True), f)
    with pytest.raises(ConversionError) as e:
        from_torch.import_checkpoint(hf, str(tmp_path / "o3"), token_space="tiny")
    assert len(e.value.problems) == 3 and "grouped-query" in str(e.value) and "block_type='sequential'" in str(e.value)
    with open(os.path.join(hf, "config.json"), "w") as f:
        json.dump(llada_config_json(cfg, 800, embedding_size=672), f)
    with pytest.raises(ConversionError, match="embedding_size=672 but model.transformer.wte.weight has 800 rows"):
        from_torch.import_checkpoint(hf, str(tmp_path / "o4"), token_space="tiny")


def test_unknown_vocab_size_names_the_accepted_ones(tiny, tmp_path):
    _, cfg, p = tiny
    write_hf_dir(str(tmp_path / "hf"), torch_state(cfg, p, vocab=500), llada_config_json(cfg, 500), shards=1)
    with pytest.raises(ConversionError) as e:
        from_torch.import_checkpoint(str(tmp_path / "hf"), str(tmp_path / "o"), token_space="tiny")
    assert "has 500 rows; expected one of 384 (text only (plain LLaDA)), 640" in str(e.value)


def test_token_space_conflict_and_existing_step(tiny, tmp_path):
    root, _, _ = tiny
    hf = str(root / "hf_conflict")
    to_torch.export_checkpoint(str(root / "ck"), hf, dtype="fp32")
    with pytest.raises(ConversionError, match="token space conflict"):
        from_torch.import_checkpoint(hf, str(tmp_path / "o"), token_space="dynin_omni")
    from_torch.import_checkpoint(hf, str(tmp_path / "o"))
    assert from_torch.main([hf, str(tmp_path / "o")]) == 2  # step 0 exists already


def test_pytorch_model_bin(tiny, tmp_path):
    torch = pytest.importorskip("torch")
    _, cfg, p = tiny
    state = {k: torch.from_numpy(v.copy()).to(torch.bfloat16) for k, v in torch_state(cfg, p).items()}
    (tmp_path / "hf").mkdir()
    torch.save(state, str(tmp_path / "hf" / "pytorch_model.bin"))
    (tmp_path / "hf" / "config.json").write_text(json.dumps(llada_config_json(cfg, 800)))
    from_torch.import_checkpoint(str(tmp_path / "hf"), str(tmp_path / "o"), token_space="tiny")
    back, _ = _read_back(str(tmp_path / "o"), cfg)
    want = {k: torch.from_numpy(v.copy()).to(torch.bfloat16).float().numpy() for k, v in p.items()}
    for k in p:
        np.testing.assert_array_equal(back[k], want[k])


def test_weight_tying_copies_the_embedding_into_the_head(tiny, tmp_path):
    _, cfg, p = tiny
    state = torch_state(cfg, p)
    del state["model.transformer.ff_out.weight"]
    write_hf_dir(str(tmp_path / "hf"), state, llada_config_json(cfg, 800, weight_tying=True), shards=1)
    from_torch.import_checkpoint(str(tmp_path / "hf"), str(tmp_path / "o"), token_space="tiny")
    back, _ = _read_back(str(tmp_path / "o"), cfg)
    np.testing.assert_array_equal(back["head/kernel"], p["wte/embedding"].T)


def test_vision_component_hook(tmp_path, monkeypatch, capsys):
    import importlib

    calls = []
    real_import = importlib.import_module

    class FakeModule:
        @staticmethod
        def import_magvit(hf_dir, out):
            calls.append((hf_dir, out))
            return {"out": out}

    monkeypatch.setattr(importlib, "import_module",
                        lambda name: FakeModule if name.endswith("magvit_import") else real_import(name))
    assert from_torch.main(["hf/magvit", str(tmp_path / "m"), "--component", "vision"]) == 0
    assert calls == [("hf/magvit", str(tmp_path / "m"))]

    def missing(name):
        raise ModuleNotFoundError(name)

    monkeypatch.setattr(importlib, "import_module", missing)
    assert from_torch.main(["hf/magvit", str(tmp_path / "m"), "--component", "vision"]) == 2
    assert "magvit_import is not installed" in capsys.readouterr().err


def test_no_weights_and_no_config(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(ConversionError, match="pass --preset"):
        from_torch.import_checkpoint(str(tmp_path / "empty"), str(tmp_path / "o"))
    with pytest.raises(ConversionError, match="no weights in"):
        from_torch.import_checkpoint(str(tmp_path / "empty"), str(tmp_path / "o"), preset="tiny", token_space="tiny")


def test_abstract_model_matches_expected_shapes():
    cfg = model_lib.ModelConfig.preset("tiny", 800)
    shapes = orbax_io.expected_shapes(cfg)
    assert shapes["blocks/ff_out/kernel"][0] == (4, 384, 128) and shapes["head/kernel"][0] == (128, 800)


def test_upstream_llada_8b_config_maps_to_the_8b_preset():
    """The fields of GSAI-ML/LLaDA-8B-Instruct config.json (upstream_architecture.md §1.1)."""
    from dynin_jax.convert import hf_config

    upstream = {"activation_type": "silu", "alibi": False, "alibi_bias_max": 8.0, "architectures": ["LLaDAModelLM"],
                "attention_dropout": 0.0, "attention_layer_norm": False, "attention_layer_norm_with_affine": True,
                "bias_for_layer_norm": False, "block_group_size": 1, "block_type": "llama", "d_model": 4096,
                "embedding_dropout": 0.0, "embedding_size": 126464, "eos_token_id": 126081,
                "flash_attention": False, "include_bias": False, "include_qkv_bias": False, "init_fn": "mitchell",
                "input_emb_norm": False, "layer_norm_type": "rms", "layer_norm_with_affine": True,
                "mask_token_id": 126336, "max_sequence_length": 4096, "mlp_hidden_size": 12288, "mlp_ratio": 4,
                "model_type": "llada", "multi_query_attention": None, "n_heads": 32, "n_kv_heads": 32,
                "n_layers": 32, "pad_token_id": 126081, "precision": "amp_bf16", "residual_dropout": 0.0,
                "rms_norm_eps": 1e-05, "rope": True, "rope_full_precision": True, "rope_theta": 500000.0,
                "scale_logits": False, "vocab_size": 126464, "weight_tying": False}
    assert hf_config.unsupported_settings(upstream) == []
    space = TokenSpace.dynin_omni()
    cfg = from_torch.resolve_model_config(upstream, space, "8b", "float32")
    assert cfg == model_lib.ModelConfig.preset("8b", 139520)
    assert from_torch.resolve_model_config(upstream, space, None, "float32") == cfg
    assert sorted(rows.accepted_source_vocabs(space)) == [126464, 134656, 138752, 139520]
    # our own export of the 8b preset reads back to the same config
    ours = hf_config.llada_config(cfg, space, torch_dtype="bfloat16")
    assert hf_config.unsupported_settings(ours) == []
    assert from_torch.resolve_model_config(ours, space, "8b", "float32") == cfg
