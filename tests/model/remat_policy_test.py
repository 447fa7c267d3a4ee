"""Remat policies: `minimal_with_attention` keeps what cuDNN flash attention's forward hands its backward
(output and softmax statistics) and q/k after RoPE, `minimal` recomputes both. cuDNN's version and
capability checks are stubbed so the layer can be traced on CPU; nothing is lowered or run."""

from unittest import mock

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax._src.ad_checkpoint import saved_residuals
from jax._src.cudnn import fused_attention_stablehlo as cudnn_fa

from dynin_jax.model.layers import layer_forward, rope_cos_sin
from dynin_jax.model.remat import ATTENTION_KERNEL_PRIMITIVES, REMAT_POLICIES, attention_kernel_outputs

B, T, N, H, D, F = 1, 64, 2, 32, 64, 96


def _layer_and_inputs():
    rng = np.random.default_rng(0)
    shapes = {"attn_norm": (D,), "q_proj": (D, N * H), "k_proj": (D, N * H), "v_proj": (D, N * H),
              "attn_out": (N * H, D), "ff_norm": (D,), "ff_proj": (D, F), "up_proj": (D, F), "ff_out": (F, D)}
    layer = {k: jnp.asarray(rng.normal(size=s) * 0.1, jnp.bfloat16) for k, s in shapes.items()}
    x = jnp.asarray(rng.normal(size=(B, T, D)), jnp.bfloat16)
    cos, sin = rope_cos_sin(jnp.broadcast_to(jnp.arange(T), (B, T)), H, 10000.0)
    return layer, x, cos, sin


def _saved(policy_name: str) -> list[str]:
    layer, x, cos, sin = _layer_and_inputs()

    def f(x, layer):
        y = layer_forward(x, layer, cos, sin, None, n_heads=N, head_dim=H, eps=1e-5, attention_impl="cudnn")
        return jnp.sum(y.astype(jnp.float32) ** 2)

    with mock.patch.object(cudnn_fa, "check_cudnn_version", lambda: 91000), \
            mock.patch.object(cudnn_fa, "check_compute_capability", lambda *_: True):
        res = saved_residuals(jax.checkpoint(f, policy=REMAT_POLICIES[policy_name]), x, layer)
    return [str(desc) for _, desc in res]


def test_minimal_with_attention_saves_the_flash_forward_outputs():
    saved = _saved("minimal_with_attention")
    from_kernel = [d for d in saved if "dot_product_attention_fwd" in d]
    assert len(from_kernel) == 2, saved  # attention output and softmax statistics
    # the named projections, q and k after RoPE instead of before (so the backward does not re-run RoPE)
    for name in ("query_rope", "key_rope", "value_proj", "out_proj", "mlpwi_0", "mlpwi_1", "mlpwo"):
        assert any(f"'{name}'" in d for d in saved), (name, saved)
    for name in ("query_proj", "key_proj"):
        assert not any(f"'{name}'" in d for d in saved), (name, saved)


def test_minimal_recomputes_the_attention_forward():
    saved = _saved("minimal")
    assert not any("dot_product_attention_fwd" in d for d in saved), saved
    assert any("'query_proj'" in d for d in saved) and not any("'query_rope'" in d for d in saved)


@pytest.mark.parametrize("name,want", [(ATTENTION_KERNEL_PRIMITIVES[0], True), ("dot_general", False),
                                       ("dot_product_attention_bwd_wrapper", False)])
def test_attention_kernel_outputs_is_a_primitive_name_test(name, want):
    assert attention_kernel_outputs(jax.extend.core.Primitive(name)) is want
