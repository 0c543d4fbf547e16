"""The model end of the transform pipeline: a batch of per-robot tuples -> the model's typed inputs.

After the robot pipeline (``chorus.transforms.RobotPipeline``: slots, normalisation, padding) comes
this step, the same in training and serving: images uint8 (B, H, W, 3) -> float (B, 3, S, S) in
[-1, 1], letterboxed to the vision tower's size; prompt + normalised state -> π0.5's tokens.

>>> import torch
>>> from chorus.models.config import get_model_config
>>> inputs = ModelInputs(get_model_config("pi05_dummy"))
>>> batch = {"images": {"top": torch.zeros(2, 48, 64, 3, dtype=torch.uint8)},
...          "image_masks": {"top": torch.tensor([True, False])},
...          "state": torch.zeros(2, 32), "state_dim_mask": torch.arange(32).expand(2, 32) < 7,
...          "prompt": ["<YAM> giver Task: hand over", "<Kinova> taker Task: hand over"]}
>>> obs = inputs.observation(batch)
>>> tuple(obs.images["top"].shape), obs.tokens.shape[1]  # the longest prompt; padding beyond it is cut
((2, 3, 32, 32), 23)
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from chorus.errors import ChorusError
from chorus.models.config import Pi05Config
from chorus.models.pi05.model import ModelBatch, Observation
from chorus.models.tokenizer import (
    OfflineTokenizer,
    PromptTokenizer,
    SentencePieceTokenizer,
    find_tokenizer_file,
    format_prompt,
    tokenize,
)


def make_tokenizer(config: Pi05Config, path: str | Path | None = None) -> PromptTokenizer:
    """The tokenizer a config asks for; PaliGemma's needs its SentencePiece file."""
    if config.tokenizer == "offline":
        return OfflineTokenizer(config.vocab_size)
    if path is None:
        raise ChorusError(
            "this model uses PaliGemma's tokenizer: pass the path of 'paligemma_tokenizer.model' "
            "(or put that file in the checkpoint directory)"
        )
    tok = SentencePieceTokenizer(path)
    if tok.vocab_size > config.vocab_size:
        raise ChorusError(f"{path}: tokenizer has {tok.vocab_size} pieces, the model only {config.vocab_size} rows")
    return tok


def inputs_for_checkpoint(path: str | Path, config: Pi05Config) -> ModelInputs:
    """The input step for a checkpoint directory: PaliGemma's tokenizer file is looked up in it
    (``paligemma_tokenizer.model`` or ``tokenizer.model``, also under ``assets/``)."""
    tok_file = find_tokenizer_file(Path(path)) if config.tokenizer == "paligemma" else None
    return ModelInputs(config, make_tokenizer(config, tok_file))


def resize_with_pad(images: Tensor, size: int) -> Tensor:
    """(B, 3, H, W) float -> (B, 3, size, size): keep the aspect ratio, pad with black (-1), like openpi."""
    _, _, h, w = images.shape
    if (h, w) == (size, size):
        return images
    scale = size / max(h, w)
    nh, nw = max(1, round(h * scale)), max(1, round(w * scale))
    resized = F.interpolate(images, size=(nh, nw), mode="bilinear", align_corners=False, antialias=True)
    top, left = (size - nh) // 2, (size - nw) // 2
    return F.pad(resized, (left, size - nw - left, top, size - nh - top), value=-1.0)


def image_to_model(img: Tensor, size: int) -> Tensor:
    """(B, H, W, 3) uint8 -> (B, 3, size, size) float32 in [-1, 1]."""
    if img.dtype != torch.uint8 or img.ndim != 4 or img.shape[-1] != 3:
        raise ChorusError(f"images must be (B, H, W, 3) uint8, got {tuple(img.shape)} {img.dtype}")
    x = img.permute(0, 3, 1, 2).float() / 127.5 - 1.0
    return resize_with_pad(x, size).clamp(-1.0, 1.0)


class ModelInputs:
    """Collated tuples (as ``TeamTupleDataset`` yields them) -> ``Observation`` / ``ModelBatch``."""

    def __init__(
        self, config: Pi05Config, tokenizer: PromptTokenizer | None = None, *, trim_padding: bool = True
    ) -> None:
        self.config = config
        self.tokenizer = tokenizer or make_tokenizer(config)
        # Cut the prompt columns that are padding in every sample of the batch. Padding is masked, so
        # the result is the same; only the work shrinks (prompts are far shorter than max_token_len).
        self.trim_padding = trim_padding

    def prompt_length(self, prompt: str, state_dim: int) -> int:
        """Tokens ``prompt`` takes with a state of ``state_dim`` dims whose bins all print widest (the top bin):
        what a query may need at most, so a prompt that fits here never overflows in a batch."""
        widest = np.ones(state_dim)  # normalised +1 -> the top bin, the longest number
        text = format_prompt(prompt, widest, self.config.state_bins)
        return 1 + len(self.tokenizer.encode(text))  # BOS first

    def tokens(self, prompts: Sequence[str], states: Tensor, state_dim_masks: Tensor) -> tuple[Tensor, Tensor]:
        """Per sample: only the robot's real state dims go into the text (not the zero padding)."""
        c = self.config
        ids, masks = [], []
        st = states.detach().cpu().numpy()
        dm = state_dim_masks.detach().cpu().numpy().astype(bool)
        for p, s, m in zip(prompts, st, dm, strict=True):
            i, k = tokenize(self.tokenizer, p, s[m], max_len=c.max_token_len, bins=c.state_bins)
            ids.append(i)
            masks.append(k)
        tokens, mask = torch.from_numpy(np.stack(ids)), torch.from_numpy(np.stack(masks))
        if self.trim_padding:
            keep = int(mask.sum(dim=1).max())
            tokens, mask = tokens[:, :keep], mask[:, :keep]
        return tokens, mask

    def observation(self, batch: Mapping[str, Any]) -> Observation:
        prompts = batch["prompt"]
        if isinstance(prompts, str):
            raise ChorusError("'prompt' must be a list of strings, one per sample")
        size = self.config.vision.image_size
        images = {k: image_to_model(v, size) for k, v in batch["images"].items()}
        masks = {k: torch.as_tensor(batch["image_masks"][k]).bool() for k in images}
        tokens, token_mask = self.tokens(list(prompts), batch["state"], batch["state_dim_mask"])
        return Observation(images, masks, tokens, token_mask)

    def __call__(self, batch: Mapping[str, Any]) -> ModelBatch:
        actions = batch["actions"].float()
        h = self.config.action_horizon
        if actions.shape[1:] != (h, self.config.action_dim):
            raise ChorusError(
                f"action chunks are {tuple(actions.shape[1:])}, the model predicts ({h}, {self.config.action_dim}); "
                "cut tuples with the model's action_horizon"
            )
        look = batch.get("look_target")
        return ModelBatch(
            self.observation(batch),
            actions,
            batch["action_dim_mask"].bool(),
            batch["action_is_pad"].bool(),
            None if look is None else look.float(),
        )
