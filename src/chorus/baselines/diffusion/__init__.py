"""The decentralized diffusion-policy baseline (one policy per robot, trained from scratch)."""

from chorus.baselines.diffusion.model import DiffusionConfig, DiffusionPolicy

__all__ = ["DiffusionConfig", "DiffusionPolicy"]
