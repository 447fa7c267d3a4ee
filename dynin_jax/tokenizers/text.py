"""Text tokenizers (SPEC §3): a local Hugging Face `tokenizer.json` (LLaDA in real runs) or bytes.

Both map text into the text block [0, space.text_size); special and robot control ids come from the
`TokenSpace`, never from the tokenizer. Nothing here touches the network.
"""

from __future__ import annotations

import os
from typing import Protocol, Sequence, runtime_checkable

import numpy as np

from dynin_jax.tokens import TokenSpace

NUM_BYTES = 256
# Token contents whose ids must agree with the space when the tokenizer defines them (LLaDA names).
SPECIAL_CONTENTS = {"<|mdm_mask|>": "mask_id", "<|startoftext|>": "bos_id", "<|endoftext|>": "eos_id"}


@runtime_checkable
class TextTokenizer(Protocol):
    vocab_size: int
    bos_id: int
    eos_id: int
    pad_id: int

    def encode(self, text: str) -> list[int]: ...

    def decode(self, ids: Sequence[int]) -> str: ...


def _space_ids(space: TokenSpace) -> dict[str, int]:
    ids = {f"{k}_id": v for k, v in space.special_ids.items()}
    ids.update({f"<|{k}|>": v for k, v in space.control_ids.items()})
    return ids


def _int_ids(ids) -> list[int]:
    out = [int(i) for i in np.asarray(ids).reshape(-1)]
    neg = [i for i in out if i < 0]
    if neg:
        raise ValueError(f"ids must be >= 0, got {neg[0]}")
    return out


class ByteTokenizer:
    """UTF-8 bytes are ids 0..255; every special / control id of the space must lie in [256, text_size)."""

    def __init__(self, space: TokenSpace):
        ids = _space_ids(space)
        n_special = len(set(ids.values()))
        if space.text_size < NUM_BYTES + n_special:
            raise ValueError(f"ByteTokenizer needs space.text_size >= 256 + {n_special} specials, "
                             f"got text_size={space.text_size}")
        low = {k: v for k, v in ids.items() if v < NUM_BYTES}
        if low:
            raise ValueError(f"ByteTokenizer: special/control ids {low} collide with byte ids 0..255")
        self.space = space
        self.vocab_size = space.text_size
        self.bos_id, self.eos_id, self.pad_id = space.bos_id, space.eos_id, space.pad_id
        self.mask_id = space.mask_id

    def encode(self, text: str) -> list[int]:
        """No BOS / EOS added."""
        return list(text.encode("utf-8"))

    def decode(self, ids: Sequence[int]) -> str:
        """Ids >= 256 (specials, controls, other modalities) are skipped; invalid UTF-8 is replaced."""
        return bytes(i for i in _int_ids(ids) if i < NUM_BYTES).decode("utf-8", errors="replace")


class HFTokenizer:
    """A `tokenizers.Tokenizer` read from a local tokenizer.json."""

    def __init__(self, path: str | os.PathLike, space: TokenSpace):
        path = os.fspath(path)
        if not os.path.isfile(path):
            raise FileNotFoundError(f"tokenizer file not found: {path}")
        import tokenizers  # heavy-ish native module: only when a file tokenizer is used

        self.path = path
        self.space = space
        self.tokenizer = tokenizers.Tokenizer.from_file(path)
        self.vocab_size = self.tokenizer.get_vocab_size()
        self.bos_id, self.eos_id, self.pad_id = space.bos_id, space.eos_id, space.pad_id
        self.mask_id = space.mask_id

    def encode(self, text: str) -> list[int]:
        return list(self.tokenizer.encode(text, add_special_tokens=False).ids)

    def decode(self, ids: Sequence[int]) -> str:
        """Ids outside the tokenizer's vocab and special tokens are skipped."""
        keep = [i for i in _int_ids(ids) if i < self.vocab_size]
        return self.tokenizer.decode(keep, skip_special_tokens=True)

    def check_space(self) -> None:
        """Raise ValueError listing every way the tokenizer disagrees with the token space."""
        problems = []
        if self.vocab_size > self.space.text_size:
            problems.append(f"tokenizer vocab_size {self.vocab_size} > space.text_size {self.space.text_size}")
        for label, i in _space_ids(self.space).items():
            if i >= self.vocab_size:
                problems.append(f"space {label}={i} >= tokenizer vocab_size {self.vocab_size}")
        for content, field in SPECIAL_CONTENTS.items():
            tid = self.tokenizer.token_to_id(content)
            if tid is not None and tid != getattr(self.space, field):
                problems.append(f"token {content} has id {tid} but space.{field}={getattr(self.space, field)}")
        if problems:
            raise ValueError(f"tokenizer {self.path} does not match token space {self.space.name!r}: "
                             + "; ".join(problems))


def load_text_tokenizer(spec: str | os.PathLike, space: TokenSpace) -> TextTokenizer:
    """"byte" -> ByteTokenizer; otherwise a path to tokenizer.json (checked against the space)."""
    if os.fspath(spec) == "byte":
        return ByteTokenizer(space)
    tok = HFTokenizer(spec, space)
    tok.check_space()
    return tok


def encode_instruction(tok: TextTokenizer, text: str, *, max_len: int, pad_id: int) -> tuple[np.ndarray, int]:
    """BOS + text + EOS, then pad_id up to max_len -> (ids: int32[max_len], length incl. BOS and EOS)."""
    if not isinstance(text, str):
        raise ValueError(f"instruction must be a str, got {type(text).__name__}")
    if not text.strip():
        raise ValueError("instruction is empty")
    ids = [tok.bos_id, *tok.encode(text), tok.eos_id]
    if len(ids) > max_len:
        raise ValueError(f"instruction is {len(ids)} tokens with BOS/EOS, longer than max_len={max_len}: "
                         f"{text[:60]!r}")
    out = np.full((max_len,), pad_id, dtype=np.int32)
    out[: len(ids)] = ids
    return out, len(ids)
