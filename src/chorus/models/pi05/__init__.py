"""π0.5 in PyTorch: vision tower, Gemma streams, joint attention, flow matching."""

from chorus.models.pi05.model import ModelBatch, Observation, Pi05Model, PrefixCache, set_precision

__all__ = ["ModelBatch", "Observation", "Pi05Model", "PrefixCache", "set_precision"]
