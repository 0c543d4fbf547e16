"""Training throughput of pi05_tiny on this machine, and whether the data loader keeps up.

    python benchmarks/train.py [--batch-size 32] [--steps 12] [--workers 2] [--threads 2]
                               [--out benchmarks/results/train.json]

On a toy team (Kinova 15 Hz + YAM 30 Hz, two 64 px cameras each, H = 50), measured side by side:
  * the loader alone: robot-sampled batches of collated tuples per second (frames decoded once into
    memory, as training does by default; and decoded from mp4 per tuple), with worker processes;
  * one optimizer step alone on a batch already in memory (input step + loss + backward + AdamW),
    full training and LoRA, 1 and 4 noise draws;
  * `chorus train` end to end (loader, steps, logging) for a few steps.
Goal: the loader at least 5x faster than the trainer. Prints a table and writes JSON.
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path

import torch
import tyro
from rich.console import Console

from chorus.data.stats import NORM_STATS_NAME, compute_team_stats, save_stats
from chorus.data.synthetic import write_synthetic_team
from chorus.data.team import TeamDataset
from chorus.models.config import get_model_config
from chorus.models.inputs import ModelInputs
from chorus.models.lora import apply_lora
from chorus.models.pi05.model import Pi05Model
from chorus.training.config import DataConfig, OptimConfig, TrainConfig
from chorus.training.data import Slice, build_data, make_loader
from chorus.training.schedule import make_optimizer
from chorus.training.trainer import train
from common import args_dict, machine, median_ms, save, table


@dataclass(frozen=True)
class Args:
    batch_size: int = 32
    steps: int = 12  # batches timed for the loader and optimizer steps for the end-to-end run
    repeats: int = 5  # timed repeats of a single step (median)
    workers: int = 2  # DataLoader worker processes
    threads: int = 2  # torch intra-op threads
    episodes: int = 8  # toy team episodes (4 s each)
    out: Path = Path("benchmarks/results/train.json")


def loader_rate(cfg: TrainConfig, root: Path, steps: int) -> float:
    data = build_data(cfg, root, 50)
    loader = make_loader(data, cfg.replace(num_steps=steps + 2), Slice(0, 1, 1, cfg.batch_size), 0)
    it = iter(loader)
    next(it)  # workers started, first batches prefetched
    next(it)
    t = time.perf_counter()
    for _ in range(steps):
        next(it)
    return steps * cfg.batch_size / (time.perf_counter() - t)


def step_ms(cfg: TrainConfig, root: Path, finetune: str, draws: int, repeats: int) -> float:
    data = build_data(cfg, root, 50)
    from torch.utils.data import default_collate

    raw = default_collate([data.train[i] for i in range(cfg.batch_size)])
    mcfg = get_model_config("pi05_tiny")
    inputs = ModelInputs(mcfg)
    model = Pi05Model(mcfg)
    if finetune == "lora":
        model = apply_lora(model)
    opt = make_optimizer([p for p in model.parameters() if p.requires_grad], OptimConfig(peak_lr=1e-4))

    def step() -> None:
        loss = model(inputs(raw), noise_draws=draws).mean()
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)

    return median_ms(step, repeats)


def main(args: Args) -> dict:
    torch.set_num_threads(args.threads)
    console = Console()
    tmp = Path(tempfile.mkdtemp(prefix="chorus_bench_train_"))
    root = write_synthetic_team(tmp / "team", episodes=args.episodes, seconds=4.0, image_size=64, seed=0)
    save_stats(root / NORM_STATS_NAME, compute_team_stats(TeamDataset(root)))
    base = TrainConfig(
        name="bench",
        exp_name="e2e",
        model="pi05_tiny",
        finetune="full",
        data=DataConfig(path=str(root), num_workers=args.workers, val_fraction=0.0, augment_shift=4),
        optim=OptimConfig(peak_lr=1e-4, warmup_steps=1, decay_steps=100, decay_lr=1e-5),
        batch_size=args.batch_size,
        num_steps=args.steps,
        noise_draws=4,
        val_every=0,
        save_every=10_000,
        log_every=1,
        runs_dir=str(tmp / "runs"),
    )
    rows = []
    for source, workers in (("memory", args.workers), ("video", args.workers), ("memory", 0)):
        cfg = base.replace(data=replace(base.data, frame_source=source, num_workers=workers))
        rows.append(
            {
                "what": f"loader, frames from {source}, {workers} workers",
                "tuples_per_s": loader_rate(cfg, root, args.steps),
            }
        )
    for finetune in ("full", "lora"):
        for draws in (1, 4):
            ms = step_ms(base, root, finetune, draws, args.repeats)
            rows.append(
                {
                    "what": f"optimizer step alone, {finetune}, {draws} noise draw(s)",
                    "ms": ms,
                    "tuples_per_s": args.batch_size / ms * 1e3,
                }
            )
    t = time.perf_counter()
    res = train(base, show_progress=False)
    rows.append(
        {
            "what": f"chorus train end to end ({args.steps} steps, full, 4 draws, augment 4 px)",
            "tuples_per_s": res.tuples_per_s,
            "seconds": time.perf_counter() - t,
        }
    )
    loader = rows[0]["tuples_per_s"]
    trainer = next(r for r in rows if r["what"].startswith("optimizer step alone, full, 4"))["tuples_per_s"]
    t_ = table(f"pi05_tiny training, batch {args.batch_size}, {args.threads} threads", "what", "ms/step", "tuples/s")
    for r in rows:
        t_.add_row(r["what"], f"{r['ms']:.0f}" if "ms" in r else "-", f"{r['tuples_per_s']:.0f}")
    console.print(t_)
    console.print(
        f"loader / trainer (memory frames, {args.workers} workers vs full step with 4 draws): {loader / trainer:.1f}x"
    )
    return save(
        {"machine": machine(), "args": args_dict(args), "rows": rows, "loader_over_trainer": loader / trainer},
        args.out,
        console,
    )


if __name__ == "__main__":
    main(tyro.cli(Args))
