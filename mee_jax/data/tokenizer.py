"""A word-level tokenizer for language instructions, built from a dataset's instruction strings.

The small policies of the paper embed instruction words with a learned table, so a fixed vocabulary of the
training instructions is all they need. The tokenizer is saved next to the dataset and into checkpoints, so
evaluation tokenizes the environment's instructions with exactly the training vocabulary.
"""

from __future__ import annotations

import json
import pathlib
import re
from collections.abc import Iterable, Sequence

import numpy as np

from mee_jax.batch import TOKEN_LENGTH
from mee_jax.data.cache import write_json_atomically

PAD_ID = 0
UNKNOWN_ID = 1
_FIRST_WORD_ID = 2
_SEPARATOR = re.compile(r"[^0-9a-z]+")


def split_words(text: str) -> list[str]:
    """Lower-cases ``text`` and splits it on runs of non-alphanumeric characters."""
    return [word for word in _SEPARATOR.split(text.lower()) if word]


class InstructionTokenizer:
    """Maps words to ids: 0 is padding, 1 an unknown word, 2.. the vocabulary in sorted order."""

    def __init__(self, words: Sequence[str]):
        if len(set(words)) != len(words):
            raise ValueError(f"InstructionTokenizer: vocabulary has repeated words: {sorted(words)}")
        self.words: tuple[str, ...] = tuple(words)
        self._ids = {word: _FIRST_WORD_ID + i for i, word in enumerate(self.words)}

    @classmethod
    def from_texts(cls, texts: Iterable[str]) -> InstructionTokenizer:
        """The tokenizer whose vocabulary is every word of ``texts`` (sorted, so the ids do not depend on
        order)."""
        return cls(sorted({word for text in texts for word in split_words(text)}))

    @property
    def vocab_size(self) -> int:
        """Size of the embedding table a policy needs (padding and unknown ids included)."""
        return _FIRST_WORD_ID + len(self.words)

    def encode(self, texts: Sequence[str], max_len: int = TOKEN_LENGTH) -> np.ndarray:
        """Word ids of each text, padded with 0 to ``max_len``: int32 ``(len(texts), max_len)``.

        A text longer than ``max_len`` words is an error rather than silently truncated.
        """
        tokens = np.zeros((len(texts), max_len), np.int32)
        for row, text in enumerate(texts):
            ids = [self._ids.get(word, UNKNOWN_ID) for word in split_words(text)]
            if len(ids) > max_len:
                raise ValueError(f"instruction {text!r} has {len(ids)} words, more than max_len={max_len}")
            tokens[row, : len(ids)] = ids
        return tokens

    def to_dict(self) -> dict:
        """A JSON-serialisable form (for the dataset directory and checkpoints)."""
        return {"type": "word", "pad_id": PAD_ID, "unknown_id": UNKNOWN_ID, "words": list(self.words)}

    @classmethod
    def from_dict(cls, data: dict) -> InstructionTokenizer:
        if data.get("type") != "word" or data.get("pad_id") != PAD_ID or data.get("unknown_id") != UNKNOWN_ID:
            raise ValueError(f"not a word-level InstructionTokenizer: {dict(data, words='...')}")
        return cls(data["words"])

    def save(self, path: str | pathlib.Path) -> None:
        """Writes the JSON file atomically (a temporary file renamed), so a killed writer leaves no partial file."""
        write_json_atomically(path, self.to_dict())

    @classmethod
    def load(cls, path: str | pathlib.Path) -> InstructionTokenizer:
        """The tokenizer saved at ``path``; a file that is not one is a ``ValueError`` naming it."""
        try:
            data = json.loads(pathlib.Path(path).read_text())
            if not isinstance(data, dict) or not isinstance(data.get("words"), list):
                raise TypeError("expected a JSON object with a list of 'words'")
            return cls.from_dict(data)
        except (ValueError, TypeError, UnicodeDecodeError) as error:
            raise ValueError(f"{path}: not a readable tokenizer file ({str(error)[:200]})") from error
