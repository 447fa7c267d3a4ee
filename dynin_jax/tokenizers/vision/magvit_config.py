"""MagvitConfig: the sizes of a MAGViT-v2 encoder/decoder (upstream_architecture.md §5).

`MagvitConfig.upstream()` is the released model (x16, 13-bit LFQ, 8192 codes); `MagvitConfig.small()`
is the same family shrunk for simulator images (x8 or x16). The downsampling factor is
2^(len(ch_mult) - 1): one stride-2 conv after every level but the last.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from dynin_jax.tokenizers.vision.lfq import MAX_BITS

DTYPES = ("float32", "bfloat16")


def _tuple(name: str, v, n: int | None = None) -> tuple[int, ...]:
    if isinstance(v, int):
        if n is None:
            raise ValueError(f"MagvitConfig.{name}={v}: give one value per level")
        v = (v,) * n
    v = tuple(int(x) for x in v)
    if n is not None and len(v) != n:
        raise ValueError(f"MagvitConfig.{name}={v} has {len(v)} entries; expected {n} (one per level)")
    if any(x <= 0 for x in v):
        raise ValueError(f"MagvitConfig.{name}={v}: every entry must be > 0")
    return v


@dataclasses.dataclass(frozen=True)
class MagvitConfig:
    """Attributes:
      ch: base width; level l of the encoder has ch * ch_mult[l] channels.
      ch_mult / num_res_blocks: encoder levels (upstream (1,2,2,4,4) / (4,3,4,3,4)).
      dec_ch_mult / dec_num_res_blocks: decoder levels, indexed like upstream `decoder.up.{l}`
        (level 0 = full resolution; upstream (1,1,2,2,4) / (4,4,3,4,3)).
      z_channels: latent channels = LFQ bits (upstream 13 -> 8192 codes).
      num_groups, eps: GroupNorm (upstream 32, 1e-6).
      dtype: compute dtype ("bfloat16" for GPU); params stay float32, GroupNorm statistics,
        attention softmax and the LFQ sign are computed in float32.
    """

    ch: int = 128
    ch_mult: tuple[int, ...] = (1, 2, 2, 4, 4)
    num_res_blocks: tuple[int, ...] = (4, 3, 4, 3, 4)
    dec_ch_mult: tuple[int, ...] = (1, 1, 2, 2, 4)
    dec_num_res_blocks: tuple[int, ...] = (4, 4, 3, 4, 3)
    z_channels: int = 13
    num_groups: int = 32
    eps: float = 1e-6
    in_channels: int = 3
    dtype: str = "float32"

    def __post_init__(self):
        ch_mult = _tuple("ch_mult", self.ch_mult)
        n = len(ch_mult)
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731
        set_("ch_mult", ch_mult)
        set_("num_res_blocks", _tuple("num_res_blocks", self.num_res_blocks, n))
        set_("dec_ch_mult", _tuple("dec_ch_mult", self.dec_ch_mult, n))
        set_("dec_num_res_blocks", _tuple("dec_num_res_blocks", self.dec_num_res_blocks, n))
        if not 1 <= self.z_channels <= MAX_BITS:
            raise ValueError(f"MagvitConfig.z_channels={self.z_channels} (LFQ bits) must be in [1, {MAX_BITS}]")
        if self.dtype not in DTYPES:
            raise ValueError(f"MagvitConfig.dtype={self.dtype!r}; expected one of {DTYPES}")
        if self.ch <= 0 or self.num_groups <= 0 or self.in_channels <= 0:
            raise ValueError(f"MagvitConfig ch={self.ch}, num_groups={self.num_groups}, "
                             f"in_channels={self.in_channels} must all be > 0")
        widths = sorted({self.ch * m for m in self.ch_mult + self.dec_ch_mult} | {self.ch})
        bad = [w for w in widths if w % self.num_groups]
        if bad:
            raise ValueError(f"MagvitConfig: widths {bad} (ch={self.ch} x ch_mult/dec_ch_mult) are not "
                             f"divisible by num_groups={self.num_groups}")

    @property
    def bits(self) -> int:
        return self.z_channels

    @property
    def codebook_size(self) -> int:
        return 2 ** self.z_channels

    @property
    def downsample(self) -> int:
        return 2 ** (len(self.ch_mult) - 1)

    def num_tokens(self, height: int, width: int) -> int:
        f = self.downsample
        if height % f or width % f or height <= 0 or width <= 0:
            raise ValueError(f"image size {height}x{width} must be a positive multiple of the "
                             f"downsampling factor {f}")
        return (height // f) * (width // f)

    def replace(self, **kw) -> "MagvitConfig":
        return dataclasses.replace(self, **kw)

    # ---- presets --------------------------------------------------------------------------------
    @classmethod
    def upstream(cls, **kw) -> "MagvitConfig":
        """The released MAGViT-v2 (Show-o / MMaDA / Dynin-Omni `MAGVITv2()`)."""
        return cls(**kw)

    @classmethod
    def small(cls, *, downsample: int = 8, ch: int = 64, bits: int = 13, num_res_blocks: int = 2,
              num_groups: int = 32, **kw) -> "MagvitConfig":
        """Same family for simulator images: ch_mult (1,1,2,2[,4]) up to x16, mirrored decoder."""
        levels = {8: (1, 1, 2, 2), 16: (1, 1, 2, 2, 4), 4: (1, 2, 2), 2: (1, 2)}
        if downsample not in levels:
            raise ValueError(f"downsample={downsample}; expected one of {sorted(levels)}")
        mult = levels[downsample]
        n = len(mult)
        return cls(ch=ch, ch_mult=mult, num_res_blocks=(num_res_blocks,) * n, dec_ch_mult=mult,
                   dec_num_res_blocks=(num_res_blocks,) * n, z_channels=bits, num_groups=num_groups,
                   **kw)

    # ---- serialization --------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "MagvitConfig":
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - fields)
        if unknown:
            raise ValueError(f"MagvitConfig: unknown keys {unknown}; expected a subset of {sorted(fields)}")
        return cls(**d)
