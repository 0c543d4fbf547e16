"""Baselines of the paper's comparisons: a centralized VLA, per-robot VLAs without weight sharing, and a
decentralized diffusion policy."""
