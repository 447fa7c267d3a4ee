"""Variant strings of config files (`configs/x.py:tiny,segment=2`). Imports no JAX: config files are
loaded before train.py sets the GPU XLA flags."""

from __future__ import annotations


def parse_variants(arg: str, known: set[str]) -> dict:
    """'tiny,segment=2' -> {'tiny': True, 'segment': '2'}; unknown names are a ValueError."""
    out = {}
    for part in filter(None, (arg or "").split(",")):
        key, _, value = part.partition("=")
        out[key.strip()] = value.strip() if value else True
    unknown = set(out) - set(known)
    if unknown:
        raise ValueError(f"unknown config variant(s) {sorted(unknown)}; expected {sorted(known)}")
    return out
