"""Right-padding to cuDNN's length multiple leaves valid positions unchanged (checked on the XLA path)."""

import jax
import jax.numpy as jnp
import numpy as np

from dynin_jax.model import ModelConfig, apply, init
from dynin_jax.model.transformer import CUDNN_SEQ_MULTIPLE, _pad_for_cudnn


def test_pad_shapes_mask_and_invariance():
    cfg = ModelConfig.tiny(300)
    cudnn_cfg = cfg.replace(attention_impl="cudnn", dtype="bfloat16")
    tokens = jax.random.randint(jax.random.key(0), (2, 35), 0, 300)
    pos = jnp.broadcast_to(jnp.arange(35), (2, 35))
    t, m, p = _pad_for_cudnn(cudnn_cfg, tokens, None, pos)
    assert CUDNN_SEQ_MULTIPLE % 2 == 0  # cuDNN's flash backward rejects odd lengths
    width = t.shape[1]
    assert width % CUDNN_SEQ_MULTIPLE == 0 and 35 < width < 35 + CUDNN_SEQ_MULTIPLE
    assert t.shape == (2, width) and m.shape == t.shape and p.shape == t.shape
    assert bool(m[:, :35].all()) and not bool(m[:, 35:].any())
    np.testing.assert_array_equal(np.asarray(p[:, 35:]), 34)
    same = _pad_for_cudnn(cfg, tokens, None, pos)
    assert same[0] is tokens and same[1] is None
    gd, params = init(cfg, jax.random.key(1))
    with jax.default_matmul_precision("highest"):  # GPUs default to TF32 for fp32 matmuls
        ref = apply(gd, params, tokens)
        padded = apply(gd, params, t, m, positions=p)[:, :35]
    np.testing.assert_allclose(np.asarray(padded), np.asarray(ref), rtol=1e-5, atol=1e-5)
