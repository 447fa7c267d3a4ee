"""Weight import parity: a small PyTorch MAGViT-v2 written here (module tree and names as upstream
`VQGANEncoder`/`VQGANDecoder`/`LFQuantizer`), random weights, saved in diffusers style, imported;
encoder features, codes and decoder outputs must agree with the torch forward to fp32 tolerance."""

import json

import jax
import numpy as np
import pytest

torch = pytest.importorskip("torch")
nn = torch.nn
F = torch.nn.functional

from dynin_jax.tokenizers.vision import magvit  # noqa: E402
from dynin_jax.tokenizers.vision.checkpoint_io import load_tokenizer  # noqa: E402
from dynin_jax.tokenizers.vision.magvit_config import MagvitConfig  # noqa: E402
from dynin_jax.tokenizers.vision.magvit_import import (MagvitImportError, convert_state,  # noqa: E402
                                                       import_magvit, infer_config, load_torch_state,
                                                       torch_key_map)
from dynin_jax.tokens import TokenSpace  # noqa: E402

EPS = 1e-6
features = jax.jit(magvit.encoder_features, static_argnums=2)
decoder = jax.jit(magvit.decoder_forward, static_argnums=2)


# ---- the torch reference --------------------------------------------------------------------------
class Res(nn.Module):
    def __init__(self, cin, cout, groups):
        super().__init__()
        self.norm1 = nn.GroupNorm(groups, cin, eps=EPS)
        self.conv1 = nn.Conv2d(cin, cout, 3, padding=1)
        self.norm2 = nn.GroupNorm(groups, cout, eps=EPS)
        self.conv2 = nn.Conv2d(cout, cout, 3, padding=1)
        if cin != cout:
            self.nin_shortcut = nn.Conv2d(cin, cout, 1)

    def forward(self, x):
        h = self.conv1(F.silu(self.norm1(x)))
        h = self.conv2(F.silu(self.norm2(h)))
        return (self.nin_shortcut(x) if hasattr(self, "nin_shortcut") else x) + h


class Attn(nn.Module):
    def __init__(self, c, groups):
        super().__init__()
        self.norm = nn.GroupNorm(groups, c, eps=EPS)
        self.q, self.k, self.v, self.proj_out = (nn.Conv2d(c, c, 1) for _ in range(4))

    def forward(self, x):
        b, c, h, w = x.shape
        hn = self.norm(x)
        q, k, v = (m(hn).reshape(b, c, h * w) for m in (self.q, self.k, self.v))
        a = torch.softmax(torch.einsum("bci,bcj->bij", q, k) / c ** 0.5, dim=-1)
        return x + self.proj_out(torch.einsum("bij,bcj->bci", a, v).reshape(b, c, h, w))


class Sample(nn.Module):
    def __init__(self, c, down):
        super().__init__()
        self.down = down
        self.conv = nn.Conv2d(c, c, 3, stride=2 if down else 1, padding=0 if down else 1)

    def forward(self, x):
        if self.down:
            return self.conv(F.pad(x, (0, 1, 0, 1)))
        return self.conv(F.interpolate(x, scale_factor=2.0, mode="nearest"))


def _mid(c, g):
    m = nn.Module()
    m.block_1, m.attn_1, m.block_2 = Res(c, c, g), Attn(c, g), Res(c, c, g)
    return m


def _run_mid(m, h):
    return m.block_2(m.attn_1(m.block_1(h)))


class Encoder(nn.Module):
    def __init__(self, cfg: MagvitConfig):
        super().__init__()
        ch, g = cfg.ch, cfg.num_groups
        self.conv_in = nn.Conv2d(cfg.in_channels, ch, 3, padding=1)
        self.down = nn.ModuleList()
        cin = ch
        for lvl, mult in enumerate(cfg.ch_mult):
            level = nn.Module()
            level.block = nn.ModuleList()
            for _ in range(cfg.num_res_blocks[lvl]):
                level.block.append(Res(cin, ch * mult, g))
                cin = ch * mult
            level.attn = nn.ModuleList()  # upstream: empty (attn_resolutions never match)
            if lvl != len(cfg.ch_mult) - 1:
                level.downsample = Sample(cin, down=True)
            self.down.append(level)
        self.mid = _mid(cin, g)
        self.norm_out = nn.GroupNorm(g, cin, eps=EPS)
        self.conv_out = nn.Conv2d(cin, cfg.z_channels, 3, padding=1)
        self.quant_conv = nn.Conv2d(cfg.z_channels, cfg.z_channels, 1)

    def forward(self, x):
        h = self.conv_in(x)
        for level in self.down:
            for blk in level.block:
                h = blk(h)
            if hasattr(level, "downsample"):
                h = level.downsample(h)
        h = _run_mid(self.mid, h)
        return self.quant_conv(self.conv_out(F.silu(self.norm_out(h))))


class Decoder(nn.Module):
    def __init__(self, cfg: MagvitConfig):
        super().__init__()
        ch, g, n = cfg.ch, cfg.num_groups, len(cfg.dec_ch_mult)
        cin = ch * cfg.dec_ch_mult[-1]
        self.post_quant_conv = nn.Conv2d(cfg.z_channels, cfg.z_channels, 1)
        self.conv_in = nn.Conv2d(cfg.z_channels, cin, 3, padding=1)
        self.mid = _mid(cin, g)
        levels = {}
        for lvl in reversed(range(n)):
            level = nn.Module()
            level.block = nn.ModuleList()
            for _ in range(cfg.dec_num_res_blocks[lvl]):
                level.block.append(Res(cin, ch * cfg.dec_ch_mult[lvl], g))
                cin = ch * cfg.dec_ch_mult[lvl]
            level.attn = nn.ModuleList()
            if lvl != 0:
                level.upsample = Sample(cin, down=False)
            levels[lvl] = level
        self.up = nn.ModuleList([levels[lvl] for lvl in range(n)])
        self.norm_out = nn.GroupNorm(g, cin, eps=EPS)
        self.conv_out = nn.Conv2d(cin, cfg.in_channels, 3, padding=1)

    def forward(self, z):
        h = _run_mid(self.mid, self.conv_in(self.post_quant_conv(z)))
        for lvl in reversed(range(len(self.up))):
            for blk in self.up[lvl].block:
                h = blk(h)
            if hasattr(self.up[lvl], "upsample"):
                h = self.up[lvl].upsample(h)
        return self.conv_out(F.silu(self.norm_out(h)))


class Quantize(nn.Module):
    def __init__(self, bits):
        super().__init__()
        idx = torch.arange(2 ** bits)
        self.register_buffer("embedding", ((idx[:, None] >> torch.arange(bits - 1, -1, -1)) & 1).float() * 2 - 1)
        self.register_buffer("power_vals", 2 ** torch.arange(bits - 1, -1, -1))

    def indices(self, z):  # z: [B, K, h, w] -> [B, h*w]
        return (self.power_vals.reshape(1, -1, 1, 1) * (z > 0).float()).sum(1).long().reshape(z.shape[0], -1)


class TorchMagvit(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.encoder, self.decoder, self.quantize = Encoder(cfg), Decoder(cfg), Quantize(cfg.z_channels)


SMALL = MagvitConfig(ch=8, ch_mult=(1, 2, 2), num_res_blocks=(1, 2, 1), dec_ch_mult=(1, 2, 4),
                     dec_num_res_blocks=(2, 1, 1), z_channels=5, num_groups=4)


def _randomized(cfg, seed=0):
    torch.manual_seed(seed)
    model = TorchMagvit(cfg).eval()
    with torch.no_grad():
        for name, p in model.named_parameters():
            if "norm" in name:  # GroupNorm affine: away from the (1, 0) default to test the mapping
                p.copy_((1.0 if name.endswith("weight") else 0.0) + 0.3 * torch.randn_like(p))
            elif name.endswith("bias"):
                p.copy_(0.1 * torch.randn_like(p))
    return model


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    from safetensors.torch import save_file
    model = _randomized(SMALL)
    d = tmp_path_factory.mktemp("hf_magvit")
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(d / "pytorch_model.safetensors"))
    (d / "config.json").write_text(json.dumps({"_class_name": "MAGVITv2"}))
    return model, str(d)


def _images(seed, b=2, s=16):
    return np.random.default_rng(seed).integers(0, 256, (b, s, s, 3), dtype=np.uint8)


def test_inferred_config_and_encoder_decoder_parity(exported):
    model, d = exported
    state = load_torch_state(d)
    cfg = infer_config(state, num_groups=4)
    assert cfg == SMALL
    params = convert_state(state, cfg)
    img = _images(1)
    x = img.astype(np.float32) / 127.5 - 1
    with torch.no_grad():
        z_t = model.encoder(torch.from_numpy(x).permute(0, 3, 1, 2))
        ids_t = model.quantize.indices(z_t).numpy()
        codes_t = torch.where(z_t > 0, 1.0, -1.0)
        out_t = model.decoder(codes_t).permute(0, 2, 3, 1).numpy()
    z_t = z_t.permute(0, 2, 3, 1).numpy()
    z = np.asarray(features(params, x, cfg))
    np.testing.assert_allclose(z, z_t, atol=2e-5, rtol=1e-4)
    confident = np.abs(z_t).min(-1).reshape(z.shape[0], -1) > 1e-4
    ids = np.asarray(magvit.encode(params, img, cfg, vision_start=0))
    assert np.array_equal(ids[confident], ids_t[confident]) and confident.mean() > 0.9
    out = np.asarray(decoder(params, codes_t.permute(0, 2, 3, 1).numpy(), cfg))
    np.testing.assert_allclose(out, out_t, atol=2e-5, rtol=1e-4)
    # uint8 decode = upstream post-processing (clamp((x + 1) / 2) * 255), rounded
    dec = np.asarray(magvit.decode(params, ids_t, cfg))
    want = np.round(np.clip((out_t + 1) / 2, 0, 1) * 255)
    assert np.abs(dec.astype(np.int32) - want).max() <= 1


def test_import_writes_a_loadable_checkpoint(exported, tmp_path):
    model, d = exported
    space = TokenSpace.tiny(vision_size=32)
    meta = import_magvit(d, str(tmp_path / "ckpt"), cfg=SMALL, space=space)
    assert meta["source"]["upstream_config"] == {"_class_name": "MAGVITv2"} and meta["step"] == 0
    encode_fn, decode_fn, info = load_tokenizer(str(tmp_path / "ckpt"))
    assert info["config"] == SMALL and info["vision_start"] == space.vision_start
    img = _images(2, b=3)
    ids = encode_fn(img[None])  # leading dims are kept
    with torch.no_grad():
        z_t = model.encoder(torch.from_numpy(img.astype(np.float32) / 127.5 - 1).permute(0, 3, 1, 2))
    ids_t = model.quantize.indices(z_t).numpy() + space.vision_start
    assert ids.shape == (1, 3, 16) and ids.dtype == np.int32
    assert (ids[0] == ids_t).mean() > 0.95
    assert decode_fn(ids).shape == (1, 3, 16, 16, 3)


def test_bin_file_loads_like_safetensors(exported, tmp_path):
    model, d = exported
    torch.save(model.state_dict(), str(tmp_path / "pytorch_model.bin"))
    a, b = load_torch_state(str(tmp_path)), load_torch_state(d)
    assert sorted(a) == sorted(b)
    assert all(np.array_equal(a[k], b[k]) for k in a)


def test_missing_unexpected_and_bad_buffers_are_listed(exported):
    state = dict(load_torch_state(exported[1]))
    del state["encoder.down.1.block.0.nin_shortcut.weight"]
    state["encoder.down.0.attn.0.q.weight"] = np.zeros((8, 8, 1, 1), np.float32)
    with pytest.raises(MagvitImportError, match=r"(?s)missing \(1\): encoder.down.1.block.0.nin_shortcut.weight"
                                                r".*unexpected \(1\): encoder.down.0.attn.0.q.weight"):
        convert_state(state, SMALL)
    state = dict(load_torch_state(exported[1]))
    state["quantize.power_vals"] = state["quantize.power_vals"][::-1].copy()  # LSB-first
    with pytest.raises(MagvitImportError, match="quantize.power_vals: not the 5-bit MSB-first"):
        convert_state(state, SMALL)
    state = dict(load_torch_state(exported[1]))
    state["encoder.conv_in.weight"] = np.zeros((8, 3, 1, 1), np.float32)
    with pytest.raises(MagvitImportError, match=r"encoder.conv_in.weight -> encoder/conv_in/kernel: shape"):
        convert_state(state, SMALL)


def test_upstream_key_map_matches_the_upstream_module_tree():
    """Full-size tree on the meta device (no memory): same keys, shapes after OIHW -> HWIO."""
    cfg = MagvitConfig.upstream()
    with torch.device("meta"):
        model = TorchMagvit(cfg)
    shapes = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    kmap = torch_key_map(cfg)
    assert set(kmap) == set(shapes)
    assert "encoder.down.1.block.0.nin_shortcut.weight" in kmap
    assert "encoder.down.0.block.0.nin_shortcut.weight" not in kmap
    assert "encoder.down.4.downsample.conv.weight" not in kmap and "decoder.up.0.upsample.conv.weight" not in kmap
    abstract = magvit.abstract_params(cfg)
    n_params = 0
    for tkey, (path, kind) in kmap.items():
        if not path:
            continue
        leaf = abstract
        for p in path:
            leaf = leaf[p]
        want = shapes[tkey]
        want = (want[2], want[3], want[1], want[0]) if kind == "conv" else want
        assert leaf.shape == want, tkey
        n_params += int(np.prod(want))
    assert n_params == magvit.count_params(abstract)
    assert shapes["quantize.embedding"] == (8192, 13)


def test_weights_file_errors(tmp_path):
    with pytest.raises(MagvitImportError, match="does not exist"):
        load_torch_state(str(tmp_path / "nope"))
    (tmp_path / "a.safetensors").write_bytes(b"")
    (tmp_path / "b.safetensors").write_bytes(b"")
    with pytest.raises(MagvitImportError, match=r"no unique weights file .*a.safetensors"):
        load_torch_state(str(tmp_path))
