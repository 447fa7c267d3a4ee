"""to_torch: file layout, index, shard limits, key names / [out, in] layout, metadata files, errors.
Read back with the safetensors library (an independent reader)."""

import json
import math
import os

import ml_dtypes
import numpy as np
import pytest
from safetensors import safe_open

from convert_fixtures import ACTION_STATS, flat_params, make_checkpoint
from dynin_jax.convert import to_torch, weights_io
from dynin_jax.convert.errors import ConversionError
from dynin_jax.io import checksums
from dynin_jax.model.layers import LAYER_PARAMS
from dynin_jax.tokens import TokenSpace

SHARD = 300_000  # bytes; the largest tiny tensor (wte / head, 800 x 128 fp32) is 409600


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory):
    d = str(tmp_path_factory.mktemp("ck") / "checkpoints")
    cfg, _, params = make_checkpoint(d)
    return d, cfg, flat_params(params)


@pytest.fixture(scope="module")
def exported(tiny_ckpt, tmp_path_factory):
    d, _, _ = tiny_ckpt
    out = str(tmp_path_factory.mktemp("hf") / "tiny")
    summary = to_torch.export_checkpoint(d, out, dtype="fp32", shard_size=SHARD)
    return out, summary


def _expected_keys(cfg):
    keys = ["model.transformer.wte.weight", "model.transformer.ln_f.weight", "model.transformer.ff_out.weight"]
    keys += [f"model.transformer.blocks.{i}.{n}.weight" for i in range(cfg.n_layers) for n in LAYER_PARAMS]
    return keys


def test_index_lists_every_tensor_once_and_shards_respect_the_limit(tiny_ckpt, exported):
    _, cfg, _ = tiny_ckpt
    out, summary = exported
    with open(os.path.join(out, "model.safetensors.index.json")) as f:
        index = json.load(f)
    weight_map = index["weight_map"]
    assert sorted(weight_map) == sorted(_expected_keys(cfg)) and len(weight_map) == 4 * 9 + 3
    files = sorted(set(weight_map.values()))
    n = len(files)
    assert n == summary["num_shards"] > 2
    assert files == [f"model-{k:05d}-of-{n:05d}.safetensors" for k in range(1, n + 1)]
    seen, total = [], 0
    for name in files:
        with safe_open(os.path.join(out, name), "np") as f:
            assert f.metadata() == {"format": "pt"}
            keys = list(f.keys())
            nbytes = sum(f.get_tensor(k).nbytes for k in keys)
        seen += keys
        assert all(weight_map[k] == name for k in keys)
        # wte and the head are bigger than the limit: each must sit alone in its shard
        assert nbytes <= SHARD or len(keys) == 1, (name, nbytes)
        total += nbytes
    assert sorted(seen) == sorted(weight_map)  # every tensor in exactly one file
    assert index["metadata"]["total_size"] == total == summary["total_size"]
    assert total == 4 * cfg.num_params()


def test_values_use_upstream_names_and_out_in_layout(tiny_ckpt, exported):
    _, cfg, p = tiny_ckpt
    out, _ = exported
    with open(os.path.join(out, "model.safetensors.index.json")) as f:
        weight_map = json.load(f)["weight_map"]

    def get(key):
        with safe_open(os.path.join(out, weight_map[key]), "np") as f:
            return f.get_tensor(key)

    t = "model.transformer."
    np.testing.assert_array_equal(get(t + "wte.weight"), p["wte/embedding"])
    np.testing.assert_array_equal(get(t + "ff_out.weight"), p["head/kernel"].T)
    np.testing.assert_array_equal(get(t + "ln_f.weight"), p["ln_f/scale"])
    for i in (0, cfg.n_layers - 1):
        b = f"{t}blocks.{i}."
        q = get(b + "q_proj.weight")
        assert q.shape == (cfg.qkv_width, cfg.d_model)
        np.testing.assert_array_equal(q, p["blocks/q_proj/kernel"][i].T)
        np.testing.assert_array_equal(get(b + "ff_proj.weight"), p["blocks/ff_proj/kernel"][i].T)
        np.testing.assert_array_equal(get(b + "up_proj.weight"), p["blocks/up_proj/kernel"][i].T)
        down = get(b + "ff_out.weight")
        assert down.shape == (cfg.d_model, cfg.mlp_hidden)
        np.testing.assert_array_equal(down, p["blocks/ff_out/kernel"][i].T)
        np.testing.assert_array_equal(get(b + "attn_out.weight"), p["blocks/attn_out/kernel"][i].T)
        np.testing.assert_array_equal(get(b + "attn_norm.weight"), p["blocks/attn_norm/scale"][i])


def test_config_and_side_files(tiny_ckpt, exported):
    _, cfg, _ = tiny_ckpt
    out, summary = exported
    with open(os.path.join(out, "config.json")) as f:
        c = json.load(f)
    space = TokenSpace.tiny()
    assert c["model_type"] == "llada" and c["architectures"] == ["LLaDAModelLM"]
    assert (c["d_model"], c["n_layers"], c["n_heads"], c["n_kv_heads"], c["mlp_hidden_size"]) == (128, 4, 4, 4, 384)
    assert c["vocab_size"] == c["embedding_size"] == 800
    assert (c["mask_token_id"], c["eos_token_id"], c["pad_token_id"], c["bos_token_id"]) == (260, 257, 257, 256)
    assert c["weight_tying"] is False and c["block_type"] == "llama" and c["activation_type"] == "silu"
    assert c["layer_norm_type"] == "rms" and c["include_bias"] is False and c["rms_norm_eps"] == 1e-5
    assert c["rope_theta"] == 500000.0 and c["torch_dtype"] == "float32"
    assert c["dynin_jax"]["token_space"] == space.to_dict()
    assert c["dynin_jax"]["model_config"]["d_model"] == 128 and c["dynin_jax"]["step"] == 3
    with open(os.path.join(out, "token_space.json")) as f:
        assert TokenSpace.from_dict(json.load(f)) == space
    with open(os.path.join(out, "action_stats.json")) as f:
        assert json.load(f) == ACTION_STATS
    with open(os.path.join(out, "metadata.json")) as f:
        assert json.load(f) == {"global_step": 3}
    assert summary["step"] == 3 and summary["tokenizer"] == []
    assert not [n for n in os.listdir(os.path.dirname(out)) if ".tmp-" in n]


def test_bf16_export_rounds_to_nearest(tiny_ckpt, tmp_path):
    d, _, p = tiny_ckpt
    out = str(tmp_path / "bf16")
    to_torch.export_checkpoint(d, out, dtype="bf16")
    with safe_open(os.path.join(out, "model-00001-of-00001.safetensors"), "np") as f:
        q = f.get_tensor("model.transformer.blocks.1.q_proj.weight")
    assert q.dtype == ml_dtypes.bfloat16
    want = p["blocks/q_proj/kernel"][1].T
    np.testing.assert_array_equal(q, want.astype(ml_dtypes.bfloat16))
    assert np.abs(q.astype(np.float32) - want).max() <= np.abs(want).max() * 2.0**-8


def test_tokenizer_files_are_copied(tmp_path):
    tok_dir = tmp_path / "tok"
    tok_dir.mkdir()
    (tok_dir / "my_tokenizer.json").write_text('{"version": "1.0"}')
    (tok_dir / "tokenizer_config.json").write_text('{"a": 1}')
    d = str(tmp_path / "ck")
    make_checkpoint(d, config={"data": {"text_tokenizer": str(tok_dir / "my_tokenizer.json")}})
    summary = to_torch.export_checkpoint(d, str(tmp_path / "hf"))
    assert summary["tokenizer"] == ["tokenizer.json", "tokenizer_config.json"]
    assert (tmp_path / "hf" / "tokenizer.json").read_text() == '{"version": "1.0"}'
    assert (tmp_path / "hf" / "tokenizer_config.json").read_text() == '{"a": 1}'


def test_meta_config_shape_mismatch_lists_every_leaf_and_writes_nothing(tmp_path):
    d = str(tmp_path / "ck")
    make_checkpoint(d, n_layers=3)
    # edit the meta so it claims 4 layers: every stacked leaf disagrees
    meta_file = os.path.join(d, "3", "meta", "metadata")
    with open(meta_file) as f:
        meta = json.load(f)
    meta["model_config"]["n_layers"] = 4
    with open(meta_file, "w") as f:
        json.dump(meta, f)
    step_dir = os.path.join(d, "3")  # as if saved so (the edit alone is refused as damage)
    checksums.write(step_dir, 3, checksums.read(step_dir)["arrays"])
    out = str(tmp_path / "hf")
    with pytest.raises(ConversionError) as e:
        to_torch.export_checkpoint(d, out)
    msg = str(e.value)
    assert "do not match its model_config" in msg and len(e.value.problems) == 9
    assert "blocks/q_proj/kernel: stored shape (3, 128, 128), model_config expects (4, 128, 128)" in msg
    assert not os.path.exists(out) and not [n for n in os.listdir(tmp_path) if ".tmp-" in n]


def test_existing_output_and_missing_checkpoint_are_refused(tiny_ckpt, exported, tmp_path, capsys):
    d, _, _ = tiny_ckpt
    out, _ = exported
    with pytest.raises(ConversionError, match="exists; pass --overwrite"):
        to_torch.export_checkpoint(d, out)
    assert to_torch.main([str(tmp_path / "nothing"), str(tmp_path / "o")]) == 2
    assert "does not exist" in capsys.readouterr().err
    with pytest.raises(ConversionError, match="is step 3 but --step 7"):
        to_torch.export_checkpoint(os.path.join(d, "3"), str(tmp_path / "o"), step=7)


def test_cli_with_workdir_and_overwrite(tiny_ckpt, tmp_path, capsys):
    d, _, _ = tiny_ckpt
    workdir = os.path.dirname(d)  # holds checkpoints/
    out = tmp_path / "hf"
    out.mkdir()
    (out / "stale.txt").write_text("old")
    assert to_torch.main([workdir, str(out), "--overwrite", "--dtype", "fp32", "--shard-size", "1MB"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["num_shards"] >= math.ceil(summary["total_size"] / 1e6) == 5
    assert not (out / "stale.txt").exists() and (out / "config.json").exists()


def test_plan_shards_and_parse_size():
    f32 = np.dtype(np.float32)
    tensors = [("a", (10,), f32), ("b", (10,), f32), ("c", (30,), f32), ("d", (5,), f32), ("e", (5,), f32)]
    # limit 80 bytes: a+b=80 fit; c (120) alone; d+e=40
    assert weights_io.plan_shards(tensors, 80) == [[0, 1], [2], [3, 4]]
    assert weights_io.plan_shards(tensors, 10**9) == [[0, 1, 2, 3, 4]]
    assert weights_io.parse_size("5GB") == 5 * 10**9
    assert weights_io.parse_size("2GiB") == 2 * 2**30 and weights_io.parse_size(123) == 123
    assert weights_io.parse_size("1.5MB") == 1_500_000
    for bad in ("5 parsecs", "", "-1GB", 0):
        with pytest.raises(ValueError, match="shard size"):
            weights_io.parse_size(bad)


def test_writer_assembles_blocks_in_any_order(tmp_path):
    f32 = np.dtype(np.float32)
    bf16 = np.dtype(ml_dtypes.bfloat16)
    rng = np.random.default_rng(0)
    a = rng.normal(size=(5, 7)).astype(np.float32)
    b = rng.normal(size=(3, 4, 6)).astype(np.float32)
    w = weights_io.ShardedSafetensorsWriter(str(tmp_path), [("a", (5, 7), f32), ("b", (3, 4, 6), bf16),
                                                            ("c", (3,), f32)], 100)
    assert w.files == ["model-00001-of-00003.safetensors", "model-00002-of-00003.safetensors",
                       "model-00003-of-00003.safetensors"]
    w.write("c", np.arange(3, dtype=np.float64))          # cast to the planned dtype
    w.write_block("a", (2, 3), a[2:, 3:])                  # column-split blocks: one run per row
    w.write_block("a", (0, 0), a[:2])                       # full rows: one run
    w.write_block("a", (2, 0), a[2:, :3])
    for i in range(3):
        w.write_block("b", (i, 0, 0), b[i:i + 1])
    with pytest.raises(ValueError, match="not a planned tensor"):
        w.write("d", a)
    with pytest.raises(ValueError, match="does not fit"):
        w.write_block("a", (4, 0), a[:2])
    with pytest.raises(ValueError, match="written more than once"):
        w.write_block("c", (0,), np.zeros(1, f32))
    index = w.close()
    assert index["metadata"]["total_size"] == 5 * 7 * 4 + 3 * 4 * 6 * 2 + 3 * 4
    got = {}
    for name in w.files:
        with safe_open(str(tmp_path / name), "np") as f:
            got.update({k: f.get_tensor(k) for k in f.keys()})
    np.testing.assert_array_equal(got["a"], a)
    np.testing.assert_array_equal(got["b"], b.astype(bf16))
    assert got["b"].dtype == bf16


def test_writer_refuses_an_incomplete_tensor(tmp_path):
    f32 = np.dtype(np.float32)
    w = weights_io.ShardedSafetensorsWriter(str(tmp_path), [("a", (4, 2), f32)], 100)
    w.write_block("a", (0, 0), np.zeros((3, 2), f32))
    with pytest.raises(ValueError, match="not fully written"):
        w.close()
    w.abort()


def _save_chunked(directory: str, cfg, params, meta, chunk_bytes: int) -> None:
    """The trainer's layout (items params / opt_state / meta), with small storage chunks, as a
    sharded multi-host save or Orbax's 2 GiB cap on a big leaf would produce."""
    import jax
    import orbax.checkpoint as ocp

    save_args = jax.tree.map(lambda _: ocp.SaveArgs(chunk_byte_size=chunk_bytes), params)
    mngr = ocp.CheckpointManager(directory, options=ocp.CheckpointManagerOptions(create=True))
    mngr.save(1, args=ocp.args.Composite(params=ocp.args.StandardSave(params, save_args=save_args),
                                         opt_state=ocp.args.StandardSave({"count": np.zeros((), np.int32)}),
                                         meta=ocp.args.JsonSave(meta)))
    mngr.wait_until_finished()
    mngr.close()


def test_multi_chunk_leaves_and_the_orbax_fallback_export_exactly(tmp_path):
    import dataclasses

    import jax

    from dynin_jax import model as model_lib
    from dynin_jax.convert import keymap, orbax_io

    space = TokenSpace.tiny()
    cfg = model_lib.ModelConfig.preset("tiny", space.total)
    _, params = model_lib.init(cfg, jax.random.key(5))
    meta = {"model_config": dataclasses.asdict(cfg), "token_space": space.to_dict(), "config": {}}
    d = str(tmp_path / "ck")
    _save_chunked(d, cfg, params, meta, chunk_bytes=40_000)
    p = flat_params(params)
    reader = orbax_io.ParamReader(d, 1, cfg)
    regions = [r for r, _ in reader.chunks("blocks/ff_proj/kernel")]
    assert len(regions) > 4  # 4 x 128 x 384 fp32 = 786 KB in <= 40 KB chunks
    assert sum(np.prod([s.stop - s.start for s in r]) for r in regions) == p["blocks/ff_proj/kernel"].size
    assert len(list(orbax_io.ParamReader(d, 1, cfg, direct=False).chunks("blocks/ff_proj/kernel"))) == 1

    specs = keymap.tensor_specs(cfg)
    for direct in (True, False):
        out = tmp_path / f"out_{direct}"
        out.mkdir()
        w = weights_io.ShardedSafetensorsWriter(str(out), [(s.key, s.shape, np.float32) for s in specs], 200_000)
        to_torch.stream_tensors(orbax_io.ParamReader(d, 1, cfg, direct=direct), specs, w)
        w.close()
        got = {}
        for name in w.files:
            with safe_open(str(out / name), "np") as f:
                got.update({k: f.get_tensor(k) for k in f.keys()})
        np.testing.assert_array_equal(got["model.transformer.wte.weight"], p["wte/embedding"])
        np.testing.assert_array_equal(got["model.transformer.ff_out.weight"], p["head/kernel"].T)
        for i in range(cfg.n_layers):
            for name in LAYER_PARAMS:
                leaf = p[keymap.LAYER_PATHS[name]][i]
                np.testing.assert_array_equal(got[keymap.layer_key(name, i)], leaf.T if leaf.ndim == 2 else leaf)
