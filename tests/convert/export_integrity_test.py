"""The converters and checksums: to_torch refuses a checkpoint with a flipped byte (named error, nothing
written), an import writes checksums that verify, and a flipped byte in an imported step is refused by
the trainer's weights-only restore."""

import os
import shutil

import jax
import pytest

from convert_fixtures import flat_params, llada_config_json, make_checkpoint, torch_state, write_hf_dir
from dynin_jax import model as model_lib
from dynin_jax.convert import from_torch, to_torch
from dynin_jax.convert.errors import ConversionError
from dynin_jax.io import checksums
from dynin_jax.io.checkpoint import Checkpointer, CorruptCheckpointError




@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("integrity")
    cfg, _, params = make_checkpoint(str(root / "ck"))
    return root, cfg, flat_params(params)


def test_to_torch_refuses_a_flipped_byte_and_writes_nothing(tiny, tmp_path, capsys, faults):
    root, _, _ = tiny
    ck = str(tmp_path / "ck")
    shutil.copytree(root / "ck", ck)
    victim = faults.largest_data_file(os.path.join(ck, "3", "params"))
    faults.flip(victim)
    rel = os.path.relpath(victim, os.path.join(ck, "3"))
    out = str(tmp_path / "hf")
    with pytest.raises(ConversionError) as e:
        to_torch.export_checkpoint(ck, out, dtype="fp32")
    msg = str(e.value)
    assert "ck/3 (step 3) is damaged" in msg and f"file {rel} changed" in msg
    assert "  - array params/" in msg, msg
    assert not os.path.exists(out) and not [n for n in os.listdir(tmp_path) if ".tmp-" in n]
    assert to_torch.main([ck, out]) == 2 and "is damaged" in capsys.readouterr().err


def test_import_writes_checksums_that_verify_and_catch_a_flip(tiny, tmp_path, faults):
    _, cfg, p = tiny
    hf, out = str(tmp_path / "hf"), str(tmp_path / "out")
    write_hf_dir(hf, torch_state(cfg, p), llada_config_json(cfg, 800))
    from_torch.import_checkpoint(hf, out, token_space="tiny")
    doc = checksums.read(os.path.join(out, "0"))
    assert set(doc["arrays"]) == {f"params/{k}" for k in p}
    for k, v in p.items():  # hashed as built, equal to the hash of the values they came from
        assert doc["arrays"][f"params/{k}"]["hash"] == checksums.host_hash(v), k
    _, abstract = model_lib.abstract_params(cfg)
    device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=device), abstract)
    ck = Checkpointer(out, keep=10**6)
    ck.restore(0, abstract)  # verifies
    faults.flip(faults.largest_data_file(os.path.join(out, "0", "params")))
    with pytest.raises(CorruptCheckpointError, match=r"out/0 \(step 0\) is damaged"):
        ck.restore(0, abstract)
    ck.close()
