"""Byte and Hugging Face text tokenizers, instruction encoding."""

import dataclasses

import numpy as np
import pytest
from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers

from dynin_jax.tokenizers import text as T
from dynin_jax.tokens import TokenSpace

TINY = TokenSpace.tiny()
SENTENCES = ["pick up the red block", "put the bowl on the plate", "open the top drawer",
             "push the red block to the left", "close the drawer"]


def _wordlevel_json(path, space, n_vocab=300):
    """WordLevel tokenizer whose LLaDA-named specials sit at the space's ids; reserved slots fill the rest."""
    specials = {space.bos_id: "<|startoftext|>", space.eos_id: "<|endoftext|>", space.mask_id: "<|mdm_mask|>"}
    words = ["[UNK]"] + sorted({w for s in SENTENCES for w in s.split()})
    vocab, free = {}, (i for i in range(n_vocab) if i not in specials)
    for w in words:
        vocab[w] = next(free)
    for i in free:
        vocab[f"<|reserved_{i}|>"] = i
    vocab.update({c: i for i, c in specials.items()})
    tok = Tokenizer(models.WordLevel(vocab, unk_token="[UNK]"))
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    tok.add_special_tokens(list(specials.values()))
    tok.save(str(path))
    return vocab


def _trained_bpe_json(path):
    tok = Tokenizer(models.BPE(unk_token=None))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=320, special_tokens=["<|startoftext|>", "<|endoftext|>", "<|mdm_mask|>"],
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet(), show_progress=False)
    tok.train_from_iterator(SENTENCES * 3, trainer=trainer)
    tok.save(str(path))
    return tok


# ---- byte tokenizer -----------------------------------------------------------------------------
def test_byte_round_trip_unicode():
    tok = T.ByteTokenizer(TINY)
    assert isinstance(tok, T.TextTokenizer)
    text = "pick up the 赤い block — naïve 🤖"
    ids = tok.encode(text)
    assert ids == list(text.encode("utf-8")) and max(ids) < 256 and len(ids) > len(text)
    assert tok.decode(ids) == text
    assert tok.vocab_size == TINY.text_size
    # specials, control ids and ids of other blocks are skipped on decode
    noisy = [TINY.bos_id] + ids[:4] + [TINY.mask_id, TINY.control_id("po"), TINY.vision_start] + ids[4:] + [TINY.eos_id]
    assert tok.decode(np.array(noisy)) == text
    assert (tok.bos_id, tok.eos_id, tok.pad_id) == (256, 257, 257)


def test_byte_tokenizer_needs_room_above_bytes():
    with pytest.raises(ValueError, match="text_size"):
        T.ByteTokenizer(TokenSpace.dynin_omni().__class__(
            text_size=260, vision_size=8, speech_size=0, action_size=8, sensor_block_sizes=(), mask_id=3,
            bos_id=0, eos_id=1, pad_id=1, soi_id=2, eoi_id=4, control_start=5))
    low = dataclasses.replace(TINY, mask_id=65)
    with pytest.raises(ValueError, match="mask_id.*collide with byte ids"):
        T.ByteTokenizer(low)


# ---- Hugging Face tokenizer ---------------------------------------------------------------------
def test_hf_wordlevel_round_trip_and_check_space(tmp_path):
    path = tmp_path / "tokenizer.json"
    vocab = _wordlevel_json(path, TINY)
    tok = T.load_text_tokenizer(str(path), TINY)  # runs check_space
    assert isinstance(tok, T.HFTokenizer) and isinstance(tok, T.TextTokenizer)
    assert tok.vocab_size == 300
    ids = tok.encode("push the red block to the left")
    assert ids == [vocab[w] for w in "push the red block to the left".split()]
    assert tok.decode(ids) == "push the red block to the left"
    # special content is not split or added on encode; specials and out-of-vocab ids vanish on decode
    assert TINY.bos_id not in tok.encode("open the drawer")
    assert tok.decode([TINY.bos_id] + ids + [TINY.eos_id, TINY.vision_start + 3]) == "push the red block to the left"


def test_hf_trained_bpe_round_trip_and_mismatch(tmp_path):
    path = tmp_path / "bpe.json"
    raw = _trained_bpe_json(path)
    tok = T.HFTokenizer(path, TINY)
    text = "put the red bowl on the top plate"
    assert tok.encode(text) == raw.encode(text, add_special_tokens=False).ids
    assert tok.decode(tok.encode(text)) == text
    assert raw.token_to_id("<|endoftext|>") == 1
    with pytest.raises(ValueError) as err:
        tok.check_space()
    msg = str(err.value)
    # trained specials got ids 0, 1, 2, not the space's 256, 257, 260
    assert "<|startoftext|> has id 0 but space.bos_id=256" in msg
    assert "<|endoftext|> has id 1 but space.eos_id=257" in msg
    assert "<|mdm_mask|> has id 2 but space.mask_id=260" in msg
    with pytest.raises(ValueError, match="<\\|endoftext\\|> has id 1"):
        T.load_text_tokenizer(path, TINY)


def test_hf_check_space_vocab_limits(tmp_path):
    small = tmp_path / "small.json"
    _wordlevel_json(small, TINY, n_vocab=265)  # control ids 264.. reach past the vocab
    with pytest.raises(ValueError, match="space <\\|wm\\|>=265 >= tokenizer vocab_size 265"):
        T.HFTokenizer(small, TINY).check_space()
    big = tmp_path / "big.json"
    _wordlevel_json(big, TINY, n_vocab=400)
    with pytest.raises(ValueError, match="tokenizer vocab_size 400 > space.text_size 384"):
        T.HFTokenizer(big, TINY).check_space()


def test_hf_missing_file(tmp_path):
    missing = tmp_path / "nope" / "tokenizer.json"
    with pytest.raises(FileNotFoundError, match=str(missing)):
        T.HFTokenizer(missing, TINY)
    with pytest.raises(FileNotFoundError, match="nope"):
        T.load_text_tokenizer(str(missing), TINY)


def test_load_byte():
    assert isinstance(T.load_text_tokenizer("byte", TINY), T.ByteTokenizer)


# ---- instructions -------------------------------------------------------------------------------
def test_encode_instruction_padding_and_length():
    tok = T.ByteTokenizer(TINY)
    ids, n = T.encode_instruction(tok, "hi é", max_len=10, pad_id=TINY.pad_id)
    assert ids.dtype == np.int32 and ids.shape == (10,)
    assert ids.tolist() == [256, 104, 105, 32, 0xC3, 0xA9, 257, 257, 257, 257]
    assert n == 7
    ids, n = T.encode_instruction(tok, "ok", max_len=4, pad_id=0)  # exactly fits
    assert ids.tolist() == [256, 111, 107, 257] and n == 4
    ids, _ = T.encode_instruction(tok, "a", max_len=5, pad_id=TINY.mask_id)
    assert ids.tolist() == [256, 97, 257, 260, 260]


def test_encode_instruction_hf(tmp_path):
    path = tmp_path / "tokenizer.json"
    vocab = _wordlevel_json(path, TINY)
    tok = T.load_text_tokenizer(path, TINY)
    ids, n = T.encode_instruction(tok, "close the drawer", max_len=8, pad_id=TINY.eos_id)
    assert ids.tolist() == [TINY.bos_id, vocab["close"], vocab["the"], vocab["drawer"]] + [TINY.eos_id] * 4
    assert n == 5


def test_encode_instruction_errors():
    tok = T.ByteTokenizer(TINY)
    for empty in ("", "   ", "\n\t"):
        with pytest.raises(ValueError, match="instruction is empty"):
            T.encode_instruction(tok, empty, max_len=8, pad_id=0)
    with pytest.raises(ValueError, match="instruction is 7 tokens.*max_len=6"):
        T.encode_instruction(tok, "abcde", max_len=6, pad_id=0)
    with pytest.raises(ValueError, match="instruction must be a str"):
        T.encode_instruction(tok, b"abc", max_len=6, pad_id=0)
