"""Prompt format and both tokenizers (a SentencePiece model trained here stands in for PaliGemma's)."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest

from chorus.embodiments import list_embodiments
from chorus.errors import ChorusError
from chorus.models.tokenizer import (
    OfflineTokenizer,
    SentencePieceTokenizer,
    discretize_state,
    find_tokenizer_file,
    format_prompt,
    tokenize,
)


def test_state_bins_follow_openpi_digitize() -> None:
    edges = np.linspace(-1, 1, 257)[:-1]
    x = np.array([-1.0, -0.99, 0.0, 0.5, 0.9999])
    np.testing.assert_array_equal(discretize_state(x), np.digitize(x, edges) - 1)
    # Outside [-1, 1] lands in the edge bins (openpi would write '-1' for x < -1).
    np.testing.assert_array_equal(discretize_state(np.array([-3.0, 7.0])), [0, 255])


def test_prompt_format() -> None:
    p = "<Kinova> right_arm Task: lift\nthe basket"
    assert (
        format_prompt(p, np.array([0.0, -1.0])) == "<Kinova> right arm Task: lift the basket, State: 128 0;\nAction: "
    )
    assert format_prompt("pick up the cup", None) == "Task: pick up the cup;\nAction: "


def test_offline_tokenizer_is_deterministic_and_reads_numbers_whole() -> None:
    tok = OfflineTokenizer(4096)
    a = tok.encode("<YAM> giver Task: hand over, State: 0 255 17;\nAction: ")
    assert a == OfflineTokenizer(4096).encode("<YAM> giver Task: hand over, State: 0 255 17;\nAction: ")
    numbers = [i for i in a if OfflineTokenizer._NUMBERS <= i < OfflineTokenizer._WORDS]
    assert [i - OfflineTokenizer._NUMBERS for i in numbers] == [0, 255, 17]
    assert OfflineTokenizer.NEWLINE in a and all(0 <= i < 4096 for i in a)
    assert tok.encode("YAM") != tok.encode("Kinova")


def test_identity_tokens_never_share_a_bucket() -> None:
    words = [s.token.strip("<>") for s in list_embodiments()] + ["left", "right", "giver", "taker", "lifter"]
    for vocab in (1024, 4096):
        assert OfflineTokenizer(vocab).collisions(words) == []


def test_tokenize_pads_and_refuses_to_truncate() -> None:
    tok = OfflineTokenizer(1024)
    ids, mask = tokenize(tok, "<ARX> left Task: lift", np.zeros(3), max_len=32)
    assert ids[0] == tok.bos_id and mask[: mask.sum()].all() and not mask[mask.sum() :].any()
    assert (ids[~mask] == tok.pad_id).all()
    with pytest.raises(ChorusError, match="max_token_len is 8"):
        tokenize(tok, "<ARX> left Task: lift the basket onto the mat", np.zeros(10), max_len=8)


@pytest.fixture(scope="module")
def spm_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small SentencePiece model with PaliGemma's special ids (pad 0, eos 1, bos 2, unk 3)."""
    import sentencepiece

    lines = [f"<Kinova> left Task: lift the basket, State: {i} {255 - i} 128;" for i in range(200)]
    lines += ["Action: hand over the book to the teammate", "pick and place the red cube"] * 50
    model = io.BytesIO()
    sentencepiece.SentencePieceTrainer.train(
        sentence_iterator=iter(lines),
        model_writer=model,
        vocab_size=400,
        model_type="bpe",
        byte_fallback=True,
        pad_id=0,
        eos_id=1,
        bos_id=2,
        unk_id=3,
        minloglevel=2,
        normalization_rule_name="identity",  # like PaliGemma's: a newline stays a newline
        remove_extra_whitespaces=False,
        user_defined_symbols=["\n"],
    )
    path = tmp_path_factory.mktemp("tok") / "paligemma_tokenizer.model"
    path.write_bytes(model.getvalue())
    return path


def test_sentencepiece_tokenizer_from_a_local_file(spm_file: Path) -> None:
    tok = SentencePieceTokenizer(spm_file)
    assert (tok.vocab_size, tok.bos_id, tok.pad_id) == (400, 2, 0)
    ids, mask = tokenize(tok, "<Kinova> left Task: lift the basket", np.array([0.0, 1.0]), max_len=64)
    assert ids[0] == 2
    text = tok.decode([int(i) for i in ids[1 : mask.sum()]])
    assert text == "<Kinova> left Task: lift the basket, State: 128 255;\nAction: "
    assert find_tokenizer_file(spm_file.parent) == spm_file


def test_sentencepiece_bad_files(tmp_path: Path) -> None:
    with pytest.raises(ChorusError, match="not found"):
        SentencePieceTokenizer(tmp_path / "missing.model")
    junk = tmp_path / "junk.model"
    junk.write_bytes(b"not a model")
    with pytest.raises(ChorusError, match="not a SentencePiece model"):
        SentencePieceTokenizer(junk)


def test_checkpoint_directory_finds_its_tokenizer(spm_file: Path, tmp_path: Path) -> None:
    from chorus.models.config import get_model_config
    from chorus.models.inputs import inputs_for_checkpoint

    cfg = get_model_config("pi05_dummy").replace(tokenizer="paligemma", vocab_size=400)
    with pytest.raises(ChorusError, match=r"paligemma_tokenizer\.model"):
        inputs_for_checkpoint(tmp_path, cfg)
    (tmp_path / "assets").mkdir()
    (tmp_path / "assets" / "paligemma_tokenizer.model").write_bytes(spm_file.read_bytes())
    inputs = inputs_for_checkpoint(tmp_path, cfg)
    assert isinstance(inputs.tokenizer, SentencePieceTokenizer)
    too_small = cfg.replace(vocab_size=100)
    with pytest.raises(ChorusError, match="400 pieces, the model only 100"):
        inputs_for_checkpoint(tmp_path, too_small)
