"""Serve diffusion-policy checkpoints through CHORUS's server: the same ``metadata / check / infer_batch``
interface as :class:`chorus.policy.Policy`, so clients, batching and the rollout runner are shared.

Each query carries the robot's last ``n_obs_steps`` observations stacked oldest first (the client keeps
them, see ``chorus_client.ObservationHistory``); the server keeps no per-robot state.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from chorus.baselines.diffusion.data import images_to_tensor
from chorus.baselines.diffusion.model import DiffusionPolicy
from chorus.baselines.diffusion.train import load_diffusion
from chorus.checkpoint import RobotCard
from chorus.errors import ChorusError
from chorus.policy import (
    DEFAULT_NOISE_SCALE,
    MAX_INSTRUCTION_CHARS,
    ObservationError,
    Query,
    check_noise_scale,
    check_observation,
    instruction,
    robot_metadata,
    shown,
)
from chorus.transforms import MIN_SCALE, Normalizer, resize_image


class DiffusionRobots:
    """One or more robots' diffusion policies (one network each), served together."""

    def __init__(
        self, paths: Sequence[str | Path], *, device: str = "cpu", noise_scale: float = DEFAULT_NOISE_SCALE
    ) -> None:
        self.device = device
        self.noise_scale = check_noise_scale(noise_scale)  # multiplies DDIM's starting noise (0: deterministic)
        self.models: dict[str, DiffusionPolicy] = {}
        self.robots: dict[str, RobotCard] = {}
        self.norms: dict[str, tuple[Normalizer, Normalizer]] = {}
        self.stats: dict[str, Any] = {}  # robot -> its training statistics (what probes reset a state to)
        for p in paths:
            model, card, stats, meta = load_diffusion(p)
            if card.name in self.robots:
                raise ChorusError(f"two diffusion checkpoints for robot '{card.name}'")
            self.models[card.name] = model.to(device)
            self.robots[card.name] = card
            self.stats[card.name] = stats
            # trained through the shared pipeline's quantile normalisation, with the floor it recorded
            # (checkpoints from before it was recorded were all trained with the default)
            floor = float(meta.get("train", {}).get("min_spread", MIN_SCALE))
            self.norms[card.name] = (
                Normalizer.from_stats(stats.state, min_spread=floor),
                Normalizer.from_stats(stats.action, min_spread=floor),
            )

    @classmethod
    def load(
        cls, path: str | Path, *, device: str = "cpu", noise_scale: float = DEFAULT_NOISE_SCALE
    ) -> DiffusionRobots:
        return cls([path], device=device, noise_scale=noise_scale)

    def metadata(self) -> dict[str, Any]:
        out = {
            name: robot_metadata(card, self.models[name].cfg.horizon, self.models[name].cfg.n_obs_steps)
            for name, card in self.robots.items()
        }
        return {
            "robots": out,
            "team": "",
            "source": "diffusion",
            "horizon": max(m.cfg.horizon for m in self.models.values()),
            "noise_scale": self.noise_scale,
            "instruction": {
                "keys": ["prompt", "task"],
                "max_chars": MAX_INSTRUCTION_CHARS,
                "note": "not language-conditioned: only the robot's trained task is accepted",
            },
        }

    def check(self, robot: str, obs: Mapping[str, Any]) -> None:
        if robot not in self.robots:
            raise ObservationError(f"unknown robot {shown(robot)}; this server holds {sorted(self.robots)}")
        check_observation(robot, self.robots[robot].spec, obs, history=self.models[robot].cfg.n_obs_steps)
        if "prev_actions" in obs or "delay" in obs:
            raise ObservationError("a diffusion policy does not stitch chunks: run it without real-time chunking")
        text, trained = instruction(obs), self.robots[robot].task
        if text is not None and text != trained.strip():
            raise ObservationError(
                f"a diffusion policy takes no language: it runs the task it was trained on ({trained[:80]!r}); "
                "send that prompt or none"
            )

    def _inputs(self, robot: str, obs: Mapping[str, Any]) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        cfg = self.models[robot].cfg
        s = (cfg.image_size, cfg.image_size)
        images = {
            cam: images_to_tensor(np.stack([resize_image(f, s) for f in obs["images"][cam]]))[None]
            for cam in cfg.cameras
        }  # {cam: (1, n, 3, S, S)}
        state = torch.from_numpy(self.norms[robot][0].normalize(np.asarray(obs["state"], np.float64)))[None]
        return images, state

    @torch.no_grad()
    def infer_batch(
        self, queries: Sequence[Query], *, noise: torch.Tensor | None = None, checked: bool = False
    ) -> list[np.ndarray]:
        """Per query (horizon, action_dim) float32 in the robot's units, clipped; queries of one robot share
        one forward pass."""
        if not checked:
            for q in queries:
                self.check(q.robot, q.obs)
        out: list[np.ndarray | None] = [None] * len(queries)
        for robot in dict.fromkeys(q.robot for q in queries):
            idx = [i for i, q in enumerate(queries) if q.robot == robot]
            parts = [self._inputs(robot, queries[i].obs) for i in idx]
            images = {c: torch.cat([p[0][c] for p in parts]).to(self.device) for c in parts[0][0]}
            state = torch.cat([p[1] for p in parts]).to(self.device)
            z = None if noise is None else noise[: len(idx)].to(self.device)
            actions = self.models[robot].sample(images, state, noise=z, noise_scale=self.noise_scale)
            actions = actions.float().cpu().numpy()
            spec = self.robots[robot].spec
            for i, a in zip(idx, actions, strict=True):
                out[i] = spec.clip_action(self.norms[robot][1].unnormalize(a)).astype(np.float32)
        return out  # type: ignore[return-value]

    def infer(self, robot: str, obs: Mapping[str, Any], *, noise: torch.Tensor | None = None) -> np.ndarray:
        return self.infer_batch([Query(robot, obs)], noise=noise)[0]
