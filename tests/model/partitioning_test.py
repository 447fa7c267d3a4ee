"""Logical-axis rules and the activation sharding hook."""

import jax
import numpy as np
import pytest
from jax.sharding import AxisType, PartitionSpec as P

from dynin_jax.model import ModelConfig, activation_sharding, apply, constrain, init, logical_to_spec

RULES = (("batch", ("data", "fsdp")), ("embed", "fsdp"), ("embed", "tensor"), ("mlp", "tensor"),
         ("heads", "tensor"), ("vocab", "tensor"), ("layers", None))


def test_logical_to_spec():
    assert logical_to_spec(("embed", "mlp"), RULES) == P("fsdp", "tensor")
    assert logical_to_spec(("layers", "embed", "heads"), RULES) == P(None, "fsdp", "tensor")
    # fsdp already shards batch, so embed falls through to its next rule; then mlp has nothing left
    assert logical_to_spec(("batch", "length", "embed"), RULES) == P(("data", "fsdp"), None, "tensor")
    assert logical_to_spec(("batch", "embed", "mlp"), RULES) == P(("data", "fsdp"), "tensor", None)
    assert logical_to_spec(("unknown", None), RULES) == P(None, None)


def test_constrain_is_identity_outside_context():
    x = np.zeros((2, 3))
    assert constrain(x, ("batch", "embed")) is x


@pytest.mark.skipif(jax.device_count() < 8, reason="needs 8 (fake) devices")
def test_forward_under_activation_sharding():
    mesh = jax.make_mesh((2, 2, 2), ("data", "fsdp", "tensor"), axis_types=(AxisType.Auto,) * 3)
    cfg = ModelConfig.tiny(800, n_layers=2)
    graphdef, params = init(cfg, jax.random.key(0))
    tokens = np.random.default_rng(0).integers(0, 800, (4, 8)).astype(np.int32)
    valid = np.ones((4, 8), bool)
    valid[1, 5:] = False
    ref = jax.jit(apply, static_argnums=0)(graphdef, params, tokens, valid)
    with activation_sharding(mesh, RULES):
        fn = jax.jit(apply, static_argnums=0)
        hlo = fn.lower(graphdef, params, tokens, valid).as_text()
        out = fn(graphdef, params, tokens, valid)
    # one constraint after the embedding, then residual (x2) and mlp hidden per layer
    # after the embedding, then in the (scanned) layer body: residual x2 and the mlp hidden
    n = hlo.count("sharding_constraint") + hlo.count("@Sharding")  # Shardy or GSPMD lowering
    assert n >= 4, hlo
    assert "tensor" in hlo and "fsdp" in hlo
    np.testing.assert_allclose(np.asarray(out), np.asarray(ref), atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="not in mesh.axis_names"):
        with activation_sharding(mesh, (("batch", "pipeline"),)):
            pass
