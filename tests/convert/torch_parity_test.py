"""The exported directory run by the PyTorch reference gives the JAX logits: max relative error
(max |diff| over non-pad positions / max |logit|) < 1e-5 in fp32 and < 2e-2 in bf16, tiny and small
(slow) presets, with right padding. Pad positions' logits carry no meaning (upstream averages
them differently); fp32 also checks them. Measured (CPU): tiny fp32 5.8e-7, bf16 7.5e-3;
small fp32 3.3e-6, bf16 1.35e-2 (2.07e-2 if the pad positions are included; quantizing the weights
alone gives 1.43e-2, so this is bf16 itself, not the conversion)."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from convert_fixtures import make_checkpoint  # noqa: E402
from dynin_jax import model as model_lib  # noqa: E402
from dynin_jax.convert import to_torch  # noqa: E402
from dynin_jax.convert.torch_reference import LLaDAModelLM  # noqa: E402

FP32_TOL, BF16_TOL = 1e-5, 2e-2


def _inputs(vocab: int, b: int = 2, l: int = 24, seed: int = 0):
    rng = np.random.default_rng(seed)
    ids = rng.integers(0, vocab, (b, l)).astype(np.int32)
    mask = np.ones((b, l), bool)
    mask[1, l - 7:] = False  # right padding in row 1
    return ids, mask


def _rel_err(ref: np.ndarray, got: np.ndarray) -> float:
    return float(np.abs(ref - got).max() / np.abs(ref).max())


def _torch_logits(directory: str, ids, mask) -> np.ndarray:
    model = LLaDAModelLM.from_pretrained(directory)
    with torch.no_grad():
        return model(torch.from_numpy(ids).long(), torch.from_numpy(mask)).numpy()


@pytest.fixture(scope="module", params=["tiny", pytest.param("small", marks=pytest.mark.slow)])
def exported(request, tmp_path_factory):
    root = tmp_path_factory.mktemp(request.param)
    cfg, graphdef, params = make_checkpoint(str(root / "ck"), request.param, seed=1)
    ids, mask = _inputs(cfg.vocab_size)
    jax_logits = np.asarray(model_lib.apply(graphdef, params, ids, mask))
    dirs = {}
    for dtype in ("fp32", "bf16"):
        dirs[dtype] = str(root / dtype)
        to_torch.export_checkpoint(str(root / "ck"), dirs[dtype], dtype=dtype, shard_size="50MB")
    # the JAX model on the bf16-rounded weights, in fp32: isolates the bf16 file from bf16 compute
    rounded = jax.tree.map(lambda x: x.astype(jnp.bfloat16).astype(jnp.float32), params)
    jax_rounded = np.asarray(model_lib.apply(graphdef, rounded, ids, mask))
    return request.param, dirs, ids, mask, jax_logits, jax_rounded


def test_fp32_logits_match(exported):
    preset, dirs, ids, mask, ref, _ = exported
    got = _torch_logits(dirs["fp32"], ids, mask)
    err = _rel_err(ref[mask], got[mask])
    print(f"{preset} fp32 max rel err {err:.2e} (all positions {_rel_err(ref, got):.2e})")
    assert got.shape == ref.shape and err < FP32_TOL
    assert _rel_err(ref, got) < FP32_TOL  # pad positions too: the reference mirrors the JAX model


def test_bf16_logits_match(exported):
    preset, dirs, ids, mask, ref, ref_rounded = exported
    model = LLaDAModelLM.from_pretrained(dirs["bf16"])
    assert model.model.transformer["blocks"][0].q_proj.weight.dtype == torch.bfloat16
    with torch.no_grad():
        got = model(torch.from_numpy(ids).long(), torch.from_numpy(mask)).numpy()
    err = _rel_err(ref[mask], got[mask])
    print(f"{preset} bf16 max rel err {err:.2e} (all positions {_rel_err(ref, got):.2e})")
    assert 1e-5 < err < BF16_TOL  # it did run in bf16, within the bound
    # the same bf16 file computed in fp32 equals the JAX model on bf16-rounded weights
    model32 = LLaDAModelLM.from_pretrained(dirs["bf16"], dtype=torch.float32)
    with torch.no_grad():
        got32 = model32(torch.from_numpy(ids).long(), torch.from_numpy(mask)).numpy()
    assert _rel_err(ref_rounded, got32) < FP32_TOL


def test_padding_is_masked_as_keys(exported):
    """Changing the padded tokens changes no valid position's logits (in both implementations)."""
    _, dirs, ids, mask, ref, _ = exported
    ids2 = ids.copy()
    ids2[1, ~mask[1]] = (ids2[1, ~mask[1]] + 1) % 8
    got = _torch_logits(dirs["fp32"], ids2, mask)
    np.testing.assert_allclose(got[1, mask[1]], ref[1, mask[1]], rtol=0, atol=FP32_TOL * np.abs(ref).max())


def test_reference_rejects_a_missing_tensor(tmp_path):
    from safetensors.torch import load_file, save_file

    make_checkpoint(str(tmp_path / "ck"))
    src = str(tmp_path / "export")
    to_torch.export_checkpoint(str(tmp_path / "ck"), src, dtype="fp32", shard_size="1MB")
    with open(os.path.join(src, "model.safetensors.index.json")) as f:
        files = sorted(set(json.load(f)["weight_map"].values()))
    state = {}
    for name in files:
        state.update(load_file(os.path.join(src, name)))
    del state["model.transformer.blocks.1.up_proj.weight"]
    (tmp_path / "hf").mkdir()
    save_file(state, str(tmp_path / "hf" / "model.safetensors"), metadata={"format": "pt"})
    with open(os.path.join(src, "config.json")) as f:
        (tmp_path / "hf" / "config.json").write_text(f.read())
    with pytest.raises(ValueError, match="missing model.transformer.blocks.1.up_proj.weight"):
        LLaDAModelLM.from_pretrained(str(tmp_path / "hf"))


def test_reference_imports_without_jax():
    code = ("import sys; import dynin_jax.convert.torch_reference as r; "
            "assert 'jax' not in sys.modules, 'jax was imported'; print(r.LLaDAModelLM.__name__)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=os.path.join(os.path.dirname(__file__), "..", ".."))
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "LLaDAModelLM"
