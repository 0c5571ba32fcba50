import numpy as np
import pytest

from mee_jax.data.tokenizer import InstructionTokenizer


def test_vocabulary_ids_padding_and_unknown_words():
    tokenizer = InstructionTokenizer.from_texts(["Pick up the BOWL", "put the bowl on-the plate."])
    # sorted words: bowl on pick plate put the up -> ids 2..8
    assert tokenizer.words == ("bowl", "on", "pick", "plate", "put", "the", "up")
    assert tokenizer.vocab_size == 9
    tokens = tokenizer.encode(["pick up the bowl", "the plate, the mug!"], max_len=6)
    np.testing.assert_array_equal(tokens, [[4, 8, 7, 2, 0, 0], [7, 5, 7, 1, 0, 0]])
    assert tokens.dtype == np.int32


def test_default_length_is_the_batch_contract_length():
    tokenizer = InstructionTokenizer.from_texts(["open the drawer"])
    assert tokenizer.encode(["open the drawer"]).shape == (1, 25)


def test_too_long_instruction_is_an_error_not_a_truncation():
    tokenizer = InstructionTokenizer.from_texts(["a b c"])
    with pytest.raises(ValueError, match="'a b c' has 3 words, more than max_len=2"):
        tokenizer.encode(["a b c"], max_len=2)


def test_save_load_round_trip(tmp_path):
    tokenizer = InstructionTokenizer.from_texts(["turn on the stove", "open the top drawer"])
    tokenizer.save(tmp_path / "tokenizer.json")
    loaded = InstructionTokenizer.load(tmp_path / "tokenizer.json")
    assert loaded.words == tokenizer.words
    texts = ["open the stove", "close the door"]
    np.testing.assert_array_equal(loaded.encode(texts), tokenizer.encode(texts))
