"""CHORUS w/o weight sharing (the paper's Q2 ablation): the same pretrained initialisation and recipe as
CHORUS, but one LoRA policy per robot, trained only on that robot's tuples, each deployed on its robot
(decentralized). Deployment is ``{robot: checkpoint}``: each robot's client connects to the server
holding its own policy (``chorus.runtime.evaluate.serve_checkpoints``)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from chorus.data.team import TeamDataset
from chorus.training.presets import TINY_BASE, shortened_finetune
from chorus.training.trainer import train_to_completion


def train_per_robot(
    task: str,
    data: str | Path,
    runs_dir: str | Path,
    *,
    steps: int,
    init: str | Path = TINY_BASE,
    seed: int = 0,
    look_weight: float = 0.0,
    min_spread: float | None = None,
) -> dict[str, str]:
    """One LoRA policy per robot of the team in ``data``; -> {robot: run directory}. ``look_weight``: the
    image read-out's weight (``TrainConfig.look_weight``); ``min_spread``: the normalisation floor, where it
    is not the preset's (``DataConfig.min_spread``)."""
    robots = TeamDataset(data, check_videos=False).robot_names
    out = {}
    for robot in robots:
        cfg = shortened_finetune(
            task, data=data, runs_dir=runs_dir, exp_name=robot, steps=steps, init=init, seed=seed, robots=(robot,)
        ).replace(look_weight=look_weight)
        if min_spread is not None:
            cfg = cfg.replace(data=dataclasses.replace(cfg.data, min_spread=min_spread))
        out[robot] = str(train_to_completion(cfg))  # a robot trained before an interruption is not retrained
    return out
