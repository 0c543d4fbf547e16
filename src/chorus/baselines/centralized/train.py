"""Train the centralized policy: the task's CHORUS recipe, on the team resampled into one robot."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from chorus.baselines.centralized.data import joint_env_state_names, write_centralized_team
from chorus.console import progress
from chorus.data.centralized import RateMode
from chorus.data.stats import NORM_STATS_NAME
from chorus.data.team import TeamDataset
from chorus.training.presets import TINY_BASE, shortened_finetune


def centralized_data(data: str | Path, rate: RateMode) -> Path:
    """The centralized view of the team at ``data`` (written once beside it, then reused)."""
    data = Path(data)
    out = data.parent / f"{data.name}-centralized-{rate}"
    source = TeamDataset(data, check_videos=False)
    if (out / NORM_STATS_NAME).is_file() and _looks(TeamDataset(out, check_videos=False)) == _looks(source):
        return out  # an older copy without the members' look targets is written again
    with progress() as bar:
        job = bar.add_task(f"resampling {data.name} ({rate})", total=source.num_episodes)
        write_centralized_team(data, out, rate=rate, progress=lambda n: bar.advance(job, n))
    return out


def _looks(team: TeamDataset) -> bool:
    """Whether every robot of ``team`` records its look target."""
    return joint_env_state_names(team) is not None


def train_centralized(
    task: str,
    data: str | Path,
    runs_dir: str | Path,
    *,
    rate: RateMode = "downsample",
    steps: int,
    init: str | Path = TINY_BASE,
    seed: int = 0,
    look_weight: float = 0.0,
) -> Path:
    """One LoRA policy for the whole team (the same base and schedule as CHORUS); -> its run directory.
    ``look_weight``: the image read-out (``TrainConfig.look_weight``) onto every member's look target."""
    from chorus.training.trainer import train_to_completion

    central = centralized_data(data, rate)
    cfg = shortened_finetune(task, data=central, runs_dir=runs_dir, exp_name=f"centralized-{rate}", steps=steps,
                             init=init, seed=seed)  # fmt: skip
    cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, robot_weights={}), look_weight=look_weight)
    return train_to_completion(cfg)
