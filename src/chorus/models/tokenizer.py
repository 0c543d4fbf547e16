"""Prompt tokenizers and π0.5's prompt format.

π0.5 puts the normalised robot state into the text, discretised into 256 bins:
``"<identity prompt>, State: 12 200 128;\\nAction: "``, where the data layer's identity prompt
(``"<Kinova> left Task: lift the basket"``) takes the place of openpi's ``"Task: …"``.

Two tokenizers share one interface: PaliGemma's SentencePiece model read from a local file (real
checkpoints; vocabulary 257,152), and an offline tokenizer for tiny configurations that needs no file.

>>> format_prompt("<YAM> giver Task: hand over the book", np.array([-1.0, 0.0, 0.999]))
'<YAM> giver Task: hand over the book, State: 0 128 255;\\nAction: '
>>> tok = OfflineTokenizer(4096)
>>> ids, mask = tokenize(tok, "<YAM> giver Task: hand over the book", np.zeros(2), max_len=24)
>>> int(mask.sum()), int(ids[0]) == tok.bos_id
(20, True)
"""

from __future__ import annotations

import hashlib
import re
from pathlib import Path
from typing import Protocol

import numpy as np

from chorus.errors import ChorusError

STATE_BINS = 256


class PromptTokenizer(Protocol):
    vocab_size: int
    bos_id: int
    pad_id: int

    def encode(self, text: str) -> list[int]:
        """Token ids of ``text``, without BOS."""
        ...


def discretize_state(state: np.ndarray, bins: int = STATE_BINS) -> np.ndarray:
    """Normalised state (D,) in ~[-1, 1] -> int bins 0..bins-1 (openpi's np.digitize rule; values outside
    [-1, 1] land in the edge bins rather than becoming '-1' or '256')."""
    edges = np.linspace(-1.0, 1.0, bins + 1)[:-1]
    return np.clip(np.digitize(np.asarray(state, np.float64), edges) - 1, 0, bins - 1)


def format_prompt(prompt: str, state: np.ndarray | None, bins: int = STATE_BINS) -> str:
    """π0.5's text: cleaned prompt (``Task:`` added when absent), discretised state, then ``Action: ``."""
    text = prompt.strip().replace("_", " ").replace("\n", " ")
    if "Task:" not in text:
        text = f"Task: {text}"
    if state is None:
        return f"{text};\nAction: "
    return f"{text}, State: {' '.join(map(str, discretize_state(state, bins)))};\nAction: "


def tokenize(
    tokenizer: PromptTokenizer, prompt: str, state: np.ndarray | None, *, max_len: int, bins: int = STATE_BINS
) -> tuple[np.ndarray, np.ndarray]:
    """-> ids (max_len,) int64 (BOS first, pad after) and mask (max_len,) bool. Too long is an error,
    never a silent truncation (it would cut the state off the end of the prompt)."""
    ids = [tokenizer.bos_id, *tokenizer.encode(format_prompt(prompt, state, bins))]
    if len(ids) > max_len:
        raise ChorusError(
            f"prompt needs {len(ids)} tokens but the model's max_token_len is {max_len} "
            f"(prompt: {prompt!r}); shorten it or raise max_token_len"
        )
    out = np.full(max_len, tokenizer.pad_id, np.int64)
    out[: len(ids)] = ids
    mask = np.zeros(max_len, bool)
    mask[: len(ids)] = True
    return out, mask


class OfflineTokenizer:
    """A fixed, file-free tokenizer for tiny models.

    Pieces: runs of letters (hashed into word buckets), integers 0..255 (one token each: the state bins),
    newline, and every other character as its UTF-8 bytes; spaces separate pieces and are dropped. Ids:
    0 pad, 1 eos, 2 bos, 3 newline, then 256 byte ids, 256 number ids, then the word buckets. The hash
    is blake2b, so ids are the same in every process and on every machine.
    """

    PAD, EOS, BOS, NEWLINE = 0, 1, 2, 3
    _BYTES = 4
    _NUMBERS = _BYTES + 256
    _WORDS = _NUMBERS + 256
    _PIECE = re.compile(r"[^\W\d_]+|\d+|\n|\S")

    def __init__(self, vocab_size: int) -> None:
        if vocab_size < self._WORDS + 64:
            raise ChorusError(f"the offline tokenizer needs vocab_size >= {self._WORDS + 64}, got {vocab_size}")
        self.vocab_size = vocab_size
        self.bos_id, self.pad_id, self.eos_id = self.BOS, self.PAD, self.EOS
        self._buckets = vocab_size - self._WORDS

    def word_id(self, word: str) -> int:
        h = int.from_bytes(hashlib.blake2b(word.encode(), digest_size=8).digest(), "little")
        return self._WORDS + h % self._buckets

    def _bytes(self, s: str) -> list[int]:
        return [self._BYTES + b for b in s.encode()]

    def encode(self, text: str) -> list[int]:
        ids: list[int] = []
        for piece in self._PIECE.findall(text):
            if piece == "\n":
                ids.append(self.NEWLINE)
            elif piece.isdigit():
                ids.extend([self._NUMBERS + int(piece)] if int(piece) < 256 else self._bytes(piece))
            elif piece.isalpha():
                ids.append(self.word_id(piece))
            else:
                ids.extend(self._bytes(piece))
        return ids

    def collisions(self, words: list[str]) -> list[tuple[str, str]]:
        """Pairs of distinct words that share a bucket (an identity token must never share one)."""
        seen: dict[int, str] = {}
        out = []
        for w in dict.fromkeys(words):
            i = self.word_id(w)
            if i in seen:
                out.append((seen[i], w))
            seen.setdefault(i, w)
        return out


class SentencePieceTokenizer:
    """PaliGemma's tokenizer from a local SentencePiece ``.model`` file (never downloaded here)."""

    def __init__(self, path: str | Path) -> None:
        import sentencepiece

        path = Path(path)
        if not path.is_file():
            raise ChorusError(f"{path}: SentencePiece model not found (PaliGemma's is 'paligemma_tokenizer.model')")
        try:
            self._sp = sentencepiece.SentencePieceProcessor(model_proto=path.read_bytes())
        except RuntimeError as e:
            raise ChorusError(f"{path}: not a SentencePiece model ({str(e).splitlines()[0]})") from None
        self.vocab_size = self._sp.get_piece_size()
        self.bos_id = self._sp.bos_id()
        self.eos_id = self._sp.eos_id()
        self.pad_id = max(self._sp.pad_id(), 0)

    def encode(self, text: str) -> list[int]:
        return list(self._sp.encode(text))

    def decode(self, ids: list[int]) -> str:
        return self._sp.decode(ids)


TOKENIZER_FILES = ("paligemma_tokenizer.model", "tokenizer.model")


def find_tokenizer_file(*dirs: Path | None) -> Path | None:
    for d in dirs:
        if d is None:
            continue
        for name in TOKENIZER_FILES:
            for cand in (Path(d) / name, Path(d) / "assets" / name):
                if cand.is_file():
                    return cand
    return None
