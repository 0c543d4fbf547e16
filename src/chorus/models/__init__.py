"""The backbone: π0.5 (configs, network, tokenizer, model inputs, weight layouts, LoRA)."""

from chorus.models.config import (
    GemmaConfig,
    Pi05Config,
    VisionConfig,
    get_model_config,
    list_model_configs,
    register_model_config,
)
from chorus.models.pi05 import ModelBatch, Observation, Pi05Model

__all__ = [
    "GemmaConfig",
    "ModelBatch",
    "Observation",
    "Pi05Config",
    "Pi05Model",
    "VisionConfig",
    "get_model_config",
    "list_model_configs",
    "register_model_config",
]
