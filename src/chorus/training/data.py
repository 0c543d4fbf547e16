"""The training data stream: tuples from a team or corpus, a per-step robot-sampled batch, augmentation.

The stream is a pure function of (seed, step): step s draws ``batch_size`` tuple indices from a
generator seeded with (seed, s); process r of a data-parallel world takes its slice, and each
accumulation micro-step a slice of that. Noise, flow times and augmentation shifts come from the same
kind of per-step generator. So 4 steps = 2 steps + resume + 2 steps exactly, and a world of 2
processes sees the same effective batch as one process accumulating 2 micro-steps.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import DataLoader, Sampler

from chorus.console import err_console
from chorus.data.corpus import TupleSource, open_source
from chorus.data.sampler import ForkSafeDataLoader, RobotSampler
from chorus.data.stats import (
    NORM_STATS_NAME,
    RobotStats,
    compute_team_stats,
    delta_action_stats,
    load_stats,
    save_stats,
)
from chorus.data.tuples import TeamTupleDataset, TupleConfig, split_source
from chorus.data.validate import check_video_headers
from chorus.errors import ChorusError
from chorus.training.config import TrainConfig


def step_generator(seed: int, step: int, stream: int) -> torch.Generator:
    """An independent generator per (seed, step, stream): 0 data, 1 noise/time, 2 augmentation, 3 validation,
    4 state dropout, 5 state noise."""
    return torch.Generator().manual_seed(int(np.random.SeedSequence([seed, step, stream]).generate_state(1)[0]))


@dataclass(frozen=True)
class Slice:
    """Which part of a step's global batch one process and micro-step handle."""

    rank: int
    world_size: int
    grad_accum: int
    micro: int  # tuples per micro-step per process

    def bounds(self, k: int) -> tuple[int, int]:
        """Global positions of micro-step ``k`` of this rank: ranks take contiguous blocks."""
        start = (self.rank * self.grad_accum + k) * self.micro
        return start, start + self.micro


class StepBatchSampler(Sampler[list[int]]):
    """Yields this process's micro-batches of tuple indices for steps ``start .. num_steps - 1``."""

    def __init__(self, sampler: RobotSampler, sl: Slice, *, batch_size: int, start: int, num_steps: int) -> None:
        self.sampler, self.sl, self.batch_size = sampler, sl, batch_size
        self.start, self.num_steps = start, num_steps

    def indices(self, step: int) -> np.ndarray:
        """The global batch of ``step`` (every process computes the same)."""
        self.sampler.set_epoch(step)
        return self.sampler.draw(self.batch_size)

    def __iter__(self) -> Iterator[list[int]]:
        for step in range(self.start, self.num_steps):
            idx = self.indices(step)
            for k in range(self.sl.grad_accum):
                a, b = self.sl.bounds(k)
                yield idx[a:b].tolist()

    def __len__(self) -> int:
        return (self.num_steps - self.start) * self.sl.grad_accum


@dataclass
class TrainData:
    source: TupleSource
    stats: dict[str, RobotStats]
    train: TeamTupleDataset
    val: TeamTupleDataset | None
    sampler: RobotSampler


def training_root(config: TrainConfig, run: Path, *, is_main: bool) -> Path:
    """The configured team/corpus directory, or (debug) a toy team generated once into the run directory
    by the main process (others wait at a barrier before opening it)."""
    if config.data.synthetic:
        from chorus.data.synthetic import write_synthetic_team

        root = run / "synthetic_team"
        if is_main and not (root / "team.json").is_file():
            hw = config.data.image_hw or (32, 32)
            write_synthetic_team(root, episodes=4, seconds=2.0, image_size=max(hw), seed=config.seed)
            save_stats(root / NORM_STATS_NAME, compute_team_stats(open_source(root)))
        return root
    path = Path(config.data.path)
    if not path.exists():
        hint = (
            "`chorus sim collect-pretrain --out DIR`"
            if "pretrain" in config.name
            else "`chorus sim collect TASK --out DIR` (or `chorus data team-create`)"
        )
        raise ChorusError(f"{path}: training data not found; record it with {hint} and pass --data.path DIR")
    return path


def build_data(config: TrainConfig, root: Path, horizon: int) -> TrainData:
    source = open_source(root)
    check_video_headers(source)  # a stream that cannot open fails here, not at the step that first reads it
    stats_path = Path(root) / NORM_STATS_NAME
    if not stats_path.is_file():
        raise ChorusError(f"{root}: norm stats are missing; compute them with `chorus data stats {root}`")
    d = config.data
    stats = delta_action_stats(source, load_stats(stats_path), d.delta_groups, horizon)
    tcfg = TupleConfig(
        horizon=horizon,
        image_hw=d.image_hw,
        norm_mode=d.norm_mode,
        min_spread=d.min_spread,
        frame_source=d.frame_source,
        delta_groups=d.delta_groups,
        blind=d.blind,
    )
    train_eps, val_eps = split_source(source, d.val_fraction, config.seed)
    if d.robots:
        names = [r.name for r in source.robots]
        unknown = sorted(set(d.robots) - set(names))
        if unknown:
            raise ChorusError(f"data.robots {unknown} are not in {root} (robots: {names})")
        train_eps = {r: (e if r in d.robots else []) for r, e in train_eps.items()}
        val_eps = {r: (e if r in d.robots else []) for r, e in val_eps.items()}
    look = look_norm(source, train_eps) if config.look_weight > 0 else None
    train = TeamTupleDataset(source, stats, tcfg, episodes=train_eps, look_norm=look)
    has_val = any(val_eps.values())
    val = (
        TeamTupleDataset(source, stats, tcfg, episodes=val_eps, look_norm=look)
        if has_val and config.val_every > 0
        else None
    )
    weighting = dict(d.robot_weights) if d.robot_weights else d.weighting
    if d.robot_weights and d.weighting == "balanced":
        raise ChorusError("data.robot_weights multiply per-tuple weights; use them with weighting 'uniform'")
    early = None
    if d.early_weight != 1.0:
        early = np.where(train.start_times() < d.early_s, d.early_weight, 1.0)  # (N,)
    sampler = RobotSampler(train, weighting, seed=config.seed, rank=0, world_size=1, tuple_weights=early)  # one stream
    return TrainData(source, stats, train, val, sampler)


#: the look target's spread below which it is only shifted (m): a target that never moves is not scaled up
LOOK_MIN_STD = 1e-3


def look_norm(source: TupleSource, episodes: dict[str, list[int]]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per robot, the mean and std of ``observation.environment_state`` over its training episodes; a robot
    whose data lacks it is a one-line error (``--look-weight`` needs it)."""
    out = {}
    for r in source.robots:
        eps = episodes.get(r.name, [])
        if not eps:
            continue
        if not r.dataset.env_state_names:
            raise ChorusError(
                f"--look-weight needs observation.environment_state (the look target `chorus sim collect` records); "
                f"robot '{r.name}' in {source.root} has none: record it, or train with --look-weight 0"
            )
        x = np.concatenate([r.dataset.episode(e).env_state for e in eps]).astype(np.float64)
        out[r.name] = (x.mean(0), np.maximum(x.std(0), LOOK_MIN_STD))
    return out


def make_loader(data: TrainData, config: TrainConfig, sl: Slice, start: int) -> DataLoader:
    batches = StepBatchSampler(data.sampler, sl, batch_size=config.batch_size, start=start, num_steps=config.num_steps)
    workers = config.data.num_workers
    if workers > 0 and config.data.frame_source == "memory":
        data.train.preload(show_progress=sl.rank == 0)  # decoded once here; forked workers share it
    return ForkSafeDataLoader(
        data.train,
        batch_sampler=batches,
        num_workers=workers,
        persistent_workers=False,
        prefetch_factor=4 if workers > 0 else None,
    )


def random_shift(images: dict[str, Tensor], pad: int, offsets: Tensor) -> dict[str, Tensor]:
    """DrQ-style augmentation: pad each (B, H, W, 3) uint8 image by ``pad`` (edge pixels repeated) and
    crop back at ``offsets`` (B, slots, 2) in [0, 2·pad], slots in sorted order."""
    if pad <= 0:
        return images
    out = {}
    for j, slot in enumerate(sorted(images)):
        img = images[slot]
        _, h, w, _ = img.shape
        x = torch.nn.functional.pad(img.permute(0, 3, 1, 2).float(), (pad, pad, pad, pad), mode="replicate")
        crops = [x[i, :, oy : oy + h, ox : ox + w] for i, (oy, ox) in enumerate(offsets[:, j].tolist())]
        out[slot] = torch.stack(crops).permute(0, 2, 3, 1).round().to(torch.uint8)
    return out


def describe(data: TrainData) -> list[tuple[str, str, int, int, float]]:
    """Per robot: name, embodiment, train tuples, val tuples, share of batches."""
    counts = data.train.robot_counts()
    val = data.val.robot_counts() if data.val is not None else {}
    shares = data.sampler.shares()
    return [(r.name, r.spec.key, counts[r.name], val.get(r.name, 0), shares[r.name]) for r in data.source.robots]


def warn_unused_robots(data: TrainData) -> None:
    for name, share in data.sampler.shares().items():
        if share == 0:
            err_console.print(f"note: robot '{name}' has sampling weight 0; its tuples are never drawn")
