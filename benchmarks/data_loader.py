"""Tuples per second through the DataLoader: frames decoded from mp4 per tuple vs. from the in-memory cache.

    python benchmarks/data_loader.py [--image-size 64] [--batches 20] [--out benchmarks/results/data_loader.json]

Writes a toy team (Kinova 15 Hz + YAM 30 Hz, two cameras each) to a temporary directory, then times
batches of the balanced robot sampler (horizon 50) for each frame source and worker count, side by side
in one run. Prints a table and writes JSON.
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import torch
import tyro
from rich.console import Console
from rich.table import Table

from chorus.data.sampler import make_dataloader
from chorus.data.stats import compute_team_stats
from chorus.data.synthetic import write_synthetic_team
from chorus.data.team import TeamDataset
from chorus.data.tuples import TeamTupleDataset, TupleConfig
from common import args_dict, machine, save


@dataclass(frozen=True)
class Args:
    image_size: int = 64  # camera resolution (square) of the toy team, and the model image size
    episodes: int = 8  # team episodes
    seconds: float = 4.0  # episode length
    batch_size: int = 32
    batches: int = 20  # timed batches per configuration (after one warm-up batch)
    workers: tuple[int, ...] = (0, 2)  # DataLoader worker counts to compare
    out: Path = Path("benchmarks/results/data_loader.json")


def time_loader(ds: TeamTupleDataset, args: Args, workers: int) -> float:
    loader = make_dataloader(
        ds,
        batch_size=args.batch_size,
        weighting="balanced",
        num_samples=args.batch_size * (args.batches + 1),
        num_workers=workers,
        seed=0,
    )
    it = iter(loader)
    next(it)  # warm-up: worker start, first container opens
    t = time.perf_counter()
    n = sum(len(b["robot"]) for b in it)
    return n / (time.perf_counter() - t)


def main(args: Args) -> dict:
    torch.set_num_threads(1)
    console = Console()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        root = write_synthetic_team(
            Path(tmp) / "team", episodes=args.episodes, seconds=args.seconds, image_size=args.image_size
        )
        record_s = time.perf_counter() - t
        team = TeamDataset(root)
        stats = compute_team_stats(team)
        for source in ("video", "memory"):
            cfg = TupleConfig(horizon=50, image_hw=(args.image_size, args.image_size), frame_source=source)
            ds = TeamTupleDataset(team, stats, cfg)
            if source == "memory":
                t = time.perf_counter()
                ds.preload(show_progress=False)
                preload_s = time.perf_counter() - t
            for w in args.workers:
                rate = time_loader(ds, args, w)
                rows.append(
                    {
                        "frame_source": source,
                        "workers": w,
                        "tuples_per_s": rate,
                        "preload_s": preload_s if source == "memory" else 0.0,
                    }
                )
    result = {
        "benchmark": "data_loader",
        "args": args_dict(args),
        "machine": machine(),
        "tuples": len(ds),
        "record_s": record_s,
        "rows": rows,
    }
    base = next(r["tuples_per_s"] for r in rows if r["frame_source"] == "video" and r["workers"] == 0)
    table = Table(title=f"DataLoader, {args.image_size} px, 2 cameras per robot, H=50, batch {args.batch_size}")
    for col in ("frames from", "workers", "tuples/s", "vs video, 0 workers", "one-off preload (s)"):
        table.add_column(col)
    for r in rows:
        table.add_row(
            r["frame_source"],
            str(r["workers"]),
            f"{r['tuples_per_s']:.0f}",
            f"{r['tuples_per_s'] / base:.1f}x",
            f"{r['preload_s']:.2f}" if r["frame_source"] == "memory" else "-",
        )
    console.print(table)
    return save(result, args.out, console)


if __name__ == "__main__":
    main(tyro.cli(Args))
