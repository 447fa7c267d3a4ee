"""Independent float64 numpy forward of the LLaDA block stack (SPEC §1), used as the test oracle.

RoPE is written as a complex rotation of the (x_j, x_{j+H/2}) pairs, not with rotate_half.
"""

import numpy as np


def np_rms_norm(x, w, eps):
    return x / np.sqrt(np.mean(x * x, axis=-1, keepdims=True) + eps) * w


def np_rope(x_blnh, positions_bl, theta):
    h = x_blnh.shape[-1]
    # Upstream forms the angle pos * inv_freq in fp32 (rope_full_precision); at position ~4000 that
    # rounding (~1e-4 rad) is part of the semantics, so the oracle rounds the same way.
    inv_freq = np.float32(1.0 / theta ** (np.arange(h // 2) * 2.0 / h))
    angle = (positions_bl[..., None, None].astype(np.float32) * inv_freq).astype(np.float64)  # [B, L, 1, H/2]
    z = (x_blnh[..., : h // 2] + 1j * x_blnh[..., h // 2:]) * np.exp(1j * angle)
    return np.concatenate([z.real, z.imag], axis=-1)


def np_attention(q, k, v, valid_bl):
    s = np.einsum("btnh,bsnh->bnts", q, k) / np.sqrt(q.shape[-1])
    s = np.where(valid_bl[:, None, None, :], s, -np.inf)
    s = s - s.max(-1, keepdims=True)
    a = np.exp(s)
    a = a / a.sum(-1, keepdims=True)
    return np.einsum("bnts,bsnh->btnh", a, v)


def np_forward(p, tokens, valid, cfg, positions=None):
    """p: nnx.to_pure_dict of the params. Returns (logits [B,L,V], hidden after ln_f [B,L,D])."""
    p = {k: {kk: {kkk: np.asarray(vvv, np.float64) for kkk, vvv in vv.items()} if isinstance(vv, dict)
                  else np.asarray(vv, np.float64) for kk, vv in v.items()} for k, v in p.items()}
    b, l = tokens.shape
    n, h = cfg.n_heads, cfg.head_dim
    if positions is None:
        positions = np.broadcast_to(np.arange(l), (b, l))
    blk = p["blocks"]
    x = p["wte"]["embedding"][tokens]
    for i in range(cfg.n_layers):
        hn = np_rms_norm(x, blk["attn_norm"]["scale"][i], cfg.rms_eps)
        q = (hn @ blk["q_proj"]["kernel"][i]).reshape(b, l, n, h)
        k = (hn @ blk["k_proj"]["kernel"][i]).reshape(b, l, n, h)
        v = (hn @ blk["v_proj"]["kernel"][i]).reshape(b, l, n, h)
        q, k = np_rope(q, positions, cfg.rope_theta), np_rope(k, positions, cfg.rope_theta)
        ctx = np_attention(q, k, v, valid).reshape(b, l, n * h)
        x = x + ctx @ blk["attn_out"]["kernel"][i]
        hn = np_rms_norm(x, blk["ff_norm"]["scale"][i], cfg.rms_eps)
        g = hn @ blk["ff_proj"]["kernel"][i]
        u = hn @ blk["up_proj"]["kernel"][i]
        x = x + (g / (1 + np.exp(-g)) * u) @ blk["ff_out"]["kernel"][i]
    hidden = np_rms_norm(x, p["ln_f"]["scale"], cfg.rms_eps)
    return hidden @ p["head"]["kernel"], hidden
