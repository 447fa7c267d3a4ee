"""MAGViT-v2 building blocks as pure functions of param dicts (NHWC activations, HWIO kernels).

Param leaves: a conv is {"kernel": [kh, kw, in, out], "bias": [out]}, a GroupNorm {"scale": [C],
"bias": [C]}. Names follow the upstream module tree (`conv1`, `norm2`, `nin_shortcut`, `q`, ...),
so a torch key `...block.0.conv1.weight` is the path `block/0/conv1/kernel`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

_DIMS = ("NHWC", "HWIO", "NHWC")


# ---- forward --------------------------------------------------------------------------------------
def conv2d(p, x_bhwc, *, stride: int = 1, padding="SAME"):
    """x: [B, H, W, Cin] -> [B, H', W', Cout]. 1x1 convs run as a matmul."""
    k = p["kernel"]
    if k.shape[0] == 1 and k.shape[1] == 1 and stride == 1:
        y = jnp.einsum("bhwi,io->bhwo", x_bhwc, k[0, 0])
    else:
        y = jax.lax.conv_general_dilated(x_bhwc, k, (stride, stride), padding, dimension_numbers=_DIMS)
    return y + p["bias"]


def group_norm(p, x_bhwc, *, groups: int, eps: float):
    """torch.nn.GroupNorm semantics (biased variance over H, W and the group's channels), in f32."""
    b, h, w, c = x_bhwc.shape
    xg = x_bhwc.astype(jnp.float32).reshape(b, h, w, groups, c // groups)
    mean = jnp.mean(xg, axis=(1, 2, 4), keepdims=True)
    var = jnp.mean(jnp.square(xg - mean), axis=(1, 2, 4), keepdims=True)
    y = ((xg - mean) * jax.lax.rsqrt(var + eps)).reshape(b, h, w, c)
    y = y * p["scale"].astype(jnp.float32) + p["bias"].astype(jnp.float32)
    return y.astype(x_bhwc.dtype)


def resnet_block(p, x, *, groups: int, eps: float):
    """GN, SiLU, conv3x3, GN, SiLU, conv3x3 (+ 1x1 `nin_shortcut` when the width changes)."""
    h = conv2d(p["conv1"], jax.nn.silu(group_norm(p["norm1"], x, groups=groups, eps=eps)))
    h = conv2d(p["conv2"], jax.nn.silu(group_norm(p["norm2"], h, groups=groups, eps=eps)))
    if "nin_shortcut" in p:
        x = conv2d(p["nin_shortcut"], x)
    return x + h


def attn_block(p, x, *, groups: int, eps: float):
    """Single-head self-attention over the H*W positions, softmax(q k^T / sqrt(C)) in f32."""
    b, h, w, c = x.shape
    hn = group_norm(p["norm"], x, groups=groups, eps=eps)
    q, k, v = (conv2d(p[n], hn).reshape(b, h * w, c) for n in ("q", "k", "v"))
    logits = jnp.einsum("bic,bjc->bij", q, k, preferred_element_type=jnp.float32) * (c ** -0.5)
    attn = jax.nn.softmax(logits, axis=-1).astype(v.dtype)
    o = jnp.einsum("bij,bjc->bic", attn, v).reshape(b, h, w, c)
    return x + conv2d(p["proj_out"], o)


def downsample(p, x):
    """Stride-2 conv3x3 after zero-padding one row at the bottom and one column at the right
    (upstream pads (0, 1, 0, 1)), so H, W -> H/2, W/2."""
    return conv2d(p["conv"], x, stride=2, padding=((0, 1), (0, 1)))


def upsample(p, x):
    """Nearest x2, then conv3x3."""
    x = jnp.repeat(jnp.repeat(x, 2, axis=1), 2, axis=2)
    return conv2d(p["conv"], x)


# ---- init ----------------------------------------------------------------------------------------
class ParamMaker:
    """Draws initial params on the host with numpy, seeded from a JAX key.

    Hundreds of differently shaped jax.random draws take minutes to compile on XLA:CPU; numpy takes
    milliseconds. `abstract=True` returns ShapeDtypeStructs instead (no allocation).
    """

    def __init__(self, key=None, *, abstract: bool = False):
        self.abstract = abstract
        if not abstract:
            data = key if getattr(key, "dtype", None) == np.uint32 else jax.random.key_data(key)
            self.rng = np.random.default_rng(np.asarray(data).ravel().tolist())

    def _out(self, shape, fill):
        if self.abstract:
            return jax.ShapeDtypeStruct(shape, jnp.float32)
        return fill(shape).astype(np.float32)

    def kernel(self, shape, scale: float = 1.0):
        """Uniform with variance scale / fan_in, fan_in = prod(shape[:-1])."""
        bound = (3.0 * scale / float(np.prod(shape[:-1]))) ** 0.5
        return self._out(shape, lambda s: self.rng.uniform(-bound, bound, s))

    def zeros(self, shape):
        return self._out(shape, np.zeros)

    def ones(self, shape):
        return self._out(shape, np.ones)


def init_conv(mk: ParamMaker, cin: int, cout: int, size: int = 3, scale: float = 1.0):
    return {"kernel": mk.kernel((size, size, cin, cout), scale), "bias": mk.zeros((cout,))}


def init_norm(mk: ParamMaker, c: int):
    return {"scale": mk.ones((c,)), "bias": mk.zeros((c,))}


def init_resnet_block(mk: ParamMaker, cin: int, cout: int):
    p = {"norm1": init_norm(mk, cin), "conv1": init_conv(mk, cin, cout), "norm2": init_norm(mk, cout),
         # small last conv: each block starts near identity, so deep stacks train stably
         "conv2": init_conv(mk, cout, cout, scale=0.1)}
    if cin != cout:
        p["nin_shortcut"] = init_conv(mk, cin, cout, size=1)
    return p


def init_attn_block(mk: ParamMaker, c: int):
    return {"norm": init_norm(mk, c), "q": init_conv(mk, c, c, 1), "k": init_conv(mk, c, c, 1),
            "v": init_conv(mk, c, c, 1), "proj_out": init_conv(mk, c, c, 1, scale=0.1)}
