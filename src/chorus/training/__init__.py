"""Training: the CHORUS recipe as a command (``chorus train PRESET --exp-name NAME``).

Presets live in a registry (:func:`register_preset`); a run writes checkpoints that serve on their own
and resume exactly; ``torchrun`` launches it data-parallel.
"""

from chorus.training.config import DataConfig, OptimConfig, TrainConfig
from chorus.training.presets import get_preset, list_presets, register_preset

__all__ = ["DataConfig", "OptimConfig", "TrainConfig", "get_preset", "list_presets", "register_preset", "train"]


def train(config: TrainConfig, **kwargs):
    from chorus.training.trainer import train as _train

    return _train(config, **kwargs)
