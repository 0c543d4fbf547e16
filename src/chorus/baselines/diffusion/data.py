"""One robot's training samples for the diffusion policy: the last ``n_obs_steps`` observations and the
next ``horizon`` actions, through the same per-robot pipeline (resize, normalise) as CHORUS.

Observation ``t`` of a sample is frame ``k``; the earlier ones are ``k-1, ...`` at the robot's own rate,
repeated at the episode start (as diffusion_policy pads its history). The robot's own cameras and state
only: the baseline is decentralized like CHORUS.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from chorus.data.corpus import open_source
from chorus.data.stats import NORM_STATS_NAME, RobotStats, load_stats
from chorus.data.tuples import TeamTupleDataset, TupleConfig, split_source
from chorus.errors import ChorusError
from chorus.transforms import MIN_SCALE


def images_to_tensor(images: np.ndarray) -> torch.Tensor:
    """(..., H, W, 3) uint8 -> (..., 3, H, W) float32 in [-1, 1]."""
    t = torch.as_tensor(np.ascontiguousarray(images)).float().div_(127.5).sub_(1.0)
    return t.movedim(-1, -3)


class HistoryDataset(torch.utils.data.Dataset):
    """Items: ``images`` {camera: (n, 3, S, S) float in [-1, 1]}, ``state`` (n, state_dim), ``actions``
    (horizon, action_dim), both normalised with the robot's stats, and ``action_is_pad`` (horizon,)."""

    def __init__(self, tuples: TeamTupleDataset, robot: str, n_obs_steps: int) -> None:
        if n_obs_steps < 1:
            raise ChorusError(f"n_obs_steps must be at least 1, got {n_obs_steps}")
        names = [r.name for r in tuples.team.robots]
        if robot not in names:
            raise ChorusError(f"robot '{robot}' is not in {tuples.team.root} (robots: {names})")
        self.tuples, self.robot, self.n = tuples, robot, n_obs_steps
        self.start, self.stop = tuples.robot_ranges[robot]
        if self.stop == self.start:
            raise ChorusError(f"robot '{robot}' has no frames in the selected episodes")
        self.spec = tuples.team.robots[names.index(robot)].spec

    def __len__(self) -> int:
        return self.stop - self.start

    def __getitem__(self, i: int) -> dict[str, Any]:
        j = self.start + i
        raw = self.tuples.raw(j)
        robot, ep, k = raw["robot"], raw["episode"], raw["frame_index"]
        pipe = self.tuples.pipelines[robot.index]
        earlier = [max(0, k - d) for d in range(self.n - 1, 0, -1)]  # oldest first
        obs = [{"state": ep.state[f], "images": self.tuples.views(robot, ep, f)} for f in earlier]
        obs.append(raw)  # frame k, with its action chunk
        states, images = [], {c.name: [] for c in self.spec.cameras}
        for o in obs:
            out = pipe.inputs(o)
            states.append(out["state"][: self.spec.state_dim])
            for c in self.spec.cameras:
                images[c.name].append(out["images"][c.slot_name])
        actions = out["actions"]
        return {
            "images": {c: images_to_tensor(np.stack(v)) for c, v in images.items()},
            "state": torch.from_numpy(np.stack(states)),
            "actions": torch.from_numpy(actions[:, : self.spec.action_dim]),
            "action_is_pad": torch.from_numpy(raw["action_is_pad"]),
        }


def robot_datasets(
    root: str | Path,
    robot: str,
    *,
    horizon: int,
    image_size: int,
    n_obs_steps: int,
    val_fraction: float,
    seed: int,
    min_spread: float = MIN_SCALE,
) -> tuple[HistoryDataset, HistoryDataset | None, RobotStats]:
    """Train / validation samples of one robot of a team (whole episodes held out), and its norm stats;
    ``min_spread`` is the normalisation floor (``chorus.transforms.Normalizer.from_stats``)."""
    source = open_source(root)
    stats = load_stats(Path(root) / NORM_STATS_NAME)
    cfg = TupleConfig(horizon=horizon, image_hw=(image_size, image_size), frame_source="memory", min_spread=min_spread)
    train_eps, val_eps = split_source(source, val_fraction, seed)
    only = {r: (e if r == robot else []) for r, e in train_eps.items()}
    train = HistoryDataset(TeamTupleDataset(source, stats, cfg, episodes=only), robot, n_obs_steps)
    val = None
    if val_eps.get(robot):
        only_val = {r: (e if r == robot else []) for r, e in val_eps.items()}
        val = HistoryDataset(TeamTupleDataset(source, stats, cfg, episodes=only_val), robot, n_obs_steps)
    return train, val, stats[robot]
