"""The robot sampler: which robot's tuple goes into each batch slot (paper §3.2, "Robot Sampler").

Three weightings of the pooled set:
- ``uniform``: every tuple equally likely, so robots appear in proportion to their frame counts (a 30 Hz
  robot contributes twice the tuples of a 15 Hz one);
- ``balanced``: every robot equally likely, tuples uniform within a robot;
- explicit per-robot weights, multiplying each of that robot's tuples (the paper's three-robot team:
  ``{"kinova": 2.0, "yam_1": 1.0, "yam_2": 1.0}``).

>>> import tempfile
>>> from pathlib import Path
>>> from chorus.data.synthetic import write_synthetic_team
>>> from chorus.data.team import TeamDataset
>>> from chorus.data.tuples import TeamTupleDataset, TupleConfig, compute_team_stats
>>> team = TeamDataset(write_synthetic_team(Path(tempfile.mkdtemp()) / "t", episodes=2, seconds=1.0))
>>> ds = TeamTupleDataset(team, compute_team_stats(team), TupleConfig(horizon=4, image_hw=(32, 32)))
>>> {k: round(v, 3) for k, v in RobotSampler(ds, "uniform").shares().items()}
{'kinova': 0.333, 'yam': 0.667}
>>> RobotSampler(ds, "balanced").shares()
{'kinova': 0.5, 'yam': 0.5}
"""

from __future__ import annotations

import gc
from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Sampler

from chorus.data.tuples import TeamTupleDataset
from chorus.errors import ChorusError, did_you_mean

Weighting = str | Mapping[str, float]


def robot_shares(counts: Mapping[str, int], weighting: Weighting) -> dict[str, float]:
    """Each robot's expected fraction of sampled tuples."""
    if isinstance(weighting, str):
        if weighting == "uniform":
            w = {r: float(n) for r, n in counts.items()}
        elif weighting == "balanced":
            w = {r: 1.0 if n > 0 else 0.0 for r, n in counts.items()}
        else:
            raise ChorusError(
                f"unknown weighting '{weighting}'{did_you_mean(weighting, ['uniform', 'balanced'])};"
                " use 'uniform', 'balanced' or a {robot: weight} mapping"
            )
    else:
        unknown = [r for r in weighting if r not in counts]
        if unknown:
            raise ChorusError(f"weights name unknown robot(s) {unknown}; the team has {list(counts)}")
        bad = {r: v for r, v in weighting.items() if not (float(v) >= 0 and np.isfinite(float(v)))}
        if bad:
            raise ChorusError(f"robot weights must be finite and non-negative, got {bad}")
        w = {r: float(weighting.get(r, 1.0)) * n for r, n in counts.items()}
    total = sum(w.values())
    if total <= 0:
        raise ChorusError("the robot weights leave nothing to sample (all zero, or the dataset is empty)")
    return {r: v / total for r, v in w.items()}


class RobotSampler(Sampler[int]):
    """Draws tuple indices with replacement: a robot by its share, then one of its tuples uniformly.

    Deterministic for a given ``seed`` and epoch (``set_epoch``), whatever the number of workers.
    ``rank``/``world_size`` give each data-parallel process its own independent stream (draws are with replacement).
    """

    def __init__(
        self,
        dataset: TeamTupleDataset,
        weighting: Weighting = "uniform",
        *,
        num_samples: int | None = None,
        seed: int = 0,
        rank: int = 0,
        world_size: int = 1,
        tuple_weights: np.ndarray | None = None,
    ) -> None:
        self.ranges = dict(dataset.robot_ranges)
        self.weighting = weighting
        self._shares = robot_shares(dataset.robot_counts(), weighting)
        #: per robot, the cumulative distribution of its tuples (None: uniform within every robot)
        self._cdf: dict[str, np.ndarray] | None = None
        if tuple_weights is not None:
            w = np.asarray(tuple_weights, np.float64)
            if w.shape != (len(dataset),) or not np.all(np.isfinite(w)) or np.any(w < 0):
                raise ChorusError(
                    f"tuple weights must be {len(dataset)} finite non-negative numbers, got shape {w.shape}"
                )
            self._cdf = {}
            for r, (a, b) in self.ranges.items():
                c = np.cumsum(w[a:b])
                if b > a and self._shares[r] > 0 and c[-1] <= 0:
                    raise ChorusError(f"the tuple weights leave robot '{r}' nothing to sample")
                self._cdf[r] = c / c[-1] if b > a and c[-1] > 0 else c
        self.num_samples = len(dataset) if num_samples is None else int(num_samples)
        self.seed, self.rank, self.world_size = seed, rank, world_size
        self.epoch = 0

    def shares(self) -> dict[str, float]:
        return dict(self._shares)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return self.num_samples

    def draw(self, n: int) -> np.ndarray:
        """``n`` tuple indices for the current epoch."""
        rng = np.random.default_rng([self.seed, self.epoch, self.rank, self.world_size])
        names = list(self.ranges)
        robots = rng.choice(len(names), size=n, p=[self._shares[r] for r in names])
        lo = np.array([self.ranges[r][0] for r in names])
        size = np.array([self.ranges[r][1] - self.ranges[r][0] for r in names])
        u = rng.random(n)
        if self._cdf is None:
            return lo[robots] + (u * size[robots]).astype(np.int64)
        out = np.empty(n, np.int64)
        for j, r in enumerate(names):
            pick = robots == j
            if pick.any():
                k = np.searchsorted(self._cdf[r], u[pick], side="right")
                out[pick] = lo[j] + np.minimum(k, size[j] - 1)
        return out

    def __iter__(self) -> Iterator[int]:
        return iter(self.draw(self.num_samples).tolist())


def _seed_worker(worker_id: int) -> None:
    # Give numpy's global RNG (used by user augmentations) a per-worker seed derived from torch's.
    np.random.seed(torch.initial_seed() % 2**32)  # noqa: NPY002


class ForkSafeDataLoader(DataLoader):
    """A DataLoader whose worker processes never garbage-collect objects of the process they forked from.

    An FFmpeg decoder left as cyclic garbage in the parent (PyAV containers and frames are common
    culprits) would otherwise be freed by a worker's collector, and freeing it waits for codec threads
    that do not exist in the child: the worker hangs for ever. Collecting and then freezing what remains
    just before the workers fork keeps every inherited object out of the workers' collections.
    """

    def __iter__(self):
        if self.num_workers == 0:
            return super().__iter__()
        gc.collect()
        gc.freeze()
        try:
            return super().__iter__()  # forks the workers (once, when they are persistent)
        finally:
            gc.unfreeze()


def make_dataloader(
    dataset: TeamTupleDataset,
    *,
    batch_size: int,
    weighting: Weighting = "uniform",
    num_samples: int | None = None,
    num_workers: int = 0,
    seed: int = 0,
    rank: int = 0,
    world_size: int = 1,
    **kwargs: Any,
) -> DataLoader:
    """A DataLoader over ``dataset`` drawing batches with a :class:`RobotSampler`."""
    sampler = RobotSampler(dataset, weighting, num_samples=num_samples, seed=seed, rank=rank, world_size=world_size)
    generator = torch.Generator().manual_seed(seed)
    return ForkSafeDataLoader(
        dataset,
        batch_size=batch_size,
        sampler=sampler,
        num_workers=num_workers,
        worker_init_fn=_seed_worker,
        generator=generator,
        persistent_workers=num_workers > 0,
        **kwargs,
    )


def describe_shares(sampler: RobotSampler, dataset: TeamTupleDataset) -> list[dict[str, Any]]:
    """Rows for a table: per robot its tuples, weight and effective share of batches."""
    counts = dataset.robot_counts()
    rows = []
    for name, share in sampler.shares().items():
        weight = (
            sampler.weighting.get(name, 1.0)
            if isinstance(sampler.weighting, Mapping)
            else ("1/robot" if sampler.weighting == "balanced" else 1.0)
        )
        rows.append({"robot": name, "tuples": counts[name], "weight": weight, "share": share})
    return rows


__all__ = ["ForkSafeDataLoader", "RobotSampler", "describe_shares", "make_dataloader", "robot_shares"]
