"""LoRA adapters through PEFT, with the paper's ranks: 16 on the VLM, 32 on the action expert.

Adapters go on every attention (q, k, v, o) and MLP (gate, up, down) projection of both Gemma streams.
Everything else is frozen, except what the config asks to train in full — by default the vision tower
and the small projections (action in/out, time MLP, vision projector), as openpi's LoRA recipes do
(they freeze only the two Gemma streams); those are saved in the adapter file through PEFT's
``modules_to_save``.

>>> from chorus.models.config import get_model_config
>>> from chorus.models.pi05 import Pi05Model
>>> model = apply_lora(Pi05Model(get_model_config("pi05_dummy")), LoraSettings(train_vision=False))
>>> counts = trainable_counts(model)
>>> counts["lora_vlm"] > 0 and counts["lora_expert"] > 0 and counts["frozen_trained"] == 0
True
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

from torch import nn

from chorus.errors import ChorusError

_PROJ = r"(self_attn\.(q|k|v|o)_proj|mlp\.(gate|up|down)_proj)"
VLM_TARGETS = rf"vlm\.layers\.\d+\.{_PROJ}"
EXPERT_TARGETS = rf"expert\.layers\.\d+\.{_PROJ}"
PROJECTIONS = ("vision_proj", "action_in_proj", "action_out_proj", "time_mlp_in", "time_mlp_out")


@dataclass(frozen=True)
class LoraSettings:
    """Where adapters go and what else trains (paper App. A: rank 16 VLM, rank 32 action expert)."""

    vlm_rank: int = 16
    vlm_alpha: float = 16.0
    expert_rank: int = 32
    expert_alpha: float = 32.0
    dropout: float = 0.0
    train_vision: bool = True  # train the SigLIP tower in full (openpi's LoRA recipes do)
    train_projections: bool = True  # train vision projector, action in/out and time MLP in full


def _peft_config(s: LoraSettings):  # -> peft.LoraConfig
    from peft import LoraConfig

    save = list(PROJECTIONS) if s.train_projections else []
    if s.train_vision:
        save.append("vision")
    return LoraConfig(
        r=s.vlm_rank,
        lora_alpha=s.vlm_alpha,
        lora_dropout=s.dropout,
        target_modules=rf"({VLM_TARGETS}|{EXPERT_TARGETS})",
        rank_pattern={EXPERT_TARGETS: s.expert_rank},
        alpha_pattern={EXPERT_TARGETS: s.expert_alpha},
        modules_to_save=save or None,
        bias="none",
    )


def apply_lora(model: nn.Module, settings: LoraSettings | None = None):  # -> peft.PeftModel
    """Wrap ``model`` with fresh adapters; only adapters (and modules_to_save) require grad afterwards.

    The returned PeftModel forwards attribute access to the model, so ``compute_loss`` and
    ``sample_actions`` are called on it as on the plain model.
    """
    from peft import get_peft_model

    settings = settings or LoraSettings()
    if settings.vlm_rank <= 0 or settings.expert_rank <= 0:
        raise ChorusError("LoRA ranks must be positive")
    return get_peft_model(model, _peft_config(settings))


def save_adapter(peft_model, path: str | Path, settings: LoraSettings | None = None) -> Path:
    """PEFT's own format: ``adapter_config.json`` + ``adapter_model.safetensors`` (+ our settings)."""
    path = Path(path)
    peft_model.save_pretrained(str(path), safe_serialization=True)
    if settings is not None:
        (path / "chorus_lora.json").write_text(json.dumps(asdict(settings), indent=2) + "\n")
    return path


def load_adapter(model: nn.Module, path: str | Path, *, trainable: bool = False):  # -> peft.PeftModel
    """Attach adapters saved by ``save_adapter`` to a base model (the same base they were trained on)."""
    from peft import PeftModel

    path = Path(path)
    if not (path / "adapter_model.safetensors").is_file():
        raise ChorusError(f"{path}: no adapter_model.safetensors (a PEFT adapter directory is expected)")
    return PeftModel.from_pretrained(model, str(path), is_trainable=trainable)


def merge(peft_model) -> nn.Module:
    """Fold the adapters into the base weights for deployment (returns the plain model)."""
    return peft_model.merge_and_unload()


def trainable_counts(model: nn.Module) -> dict[str, int]:
    """Parameter counts by role: adapters per stream, modules trained in full, and frozen ones."""
    out = {"lora_vlm": 0, "lora_expert": 0, "full_trained": 0, "frozen": 0, "frozen_trained": 0}
    for name, p in model.named_parameters():
        is_lora = "lora_" in name
        if is_lora and ".vlm." in f".{name}":
            key = "lora_vlm"
        elif is_lora:
            key = "lora_expert"
        elif p.requires_grad:
            key = "full_trained"
        else:
            key = "frozen"
        out[key] += p.numel()
        if not is_lora and p.requires_grad and ".vlm." in f".{name}" and "modules_to_save" not in name:
            out["frozen_trained"] += p.numel()  # a Gemma base weight that trains: never, under LoRA
    return out
