"""`chorus data tour`: the data layer end to end on an embedded toy team, with pictures.

Records a two-robot team at different rates (Kinova 15 Hz, YAM 30 Hz), validates it, computes per-robot
norm stats, draws batches of single-robot tuples with the balanced robot sampler through worker
processes, builds the centralized view both ways, and writes pictures of what a batch holds.
"""

from __future__ import annotations

import json
import shutil
import time
from collections import Counter
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from chorus.data.centralized import CentralizedConfig, CentralizedTeamDataset
from chorus.data.sampler import make_dataloader
from chorus.data.stats import NORM_STATS_NAME, compute_team_stats, save_stats
from chorus.data.synthetic import write_synthetic_team
from chorus.data.team import TeamDataset
from chorus.data.tuples import TeamTupleDataset, TupleConfig
from chorus.data.validate import validate_team
from chorus.errors import ChorusError

MARKER = ".chorus-data-tour"


def _prepare(out: Path) -> None:
    if out.exists():
        if not (out / MARKER).exists():
            raise ChorusError(f"{out}: exists and was not written by `chorus data tour`; choose another --out")
        shutil.rmtree(out)
    out.mkdir(parents=True)
    (out / MARKER).write_text("written by chorus data tour; safe to delete\n")


def plot_batch(batch: dict, path: Path, max_items: int = 6) -> None:
    """One row per tuple: its camera slots and its normalised action chunk, titled with its prompt."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    slots = list(batch["images"])
    n = min(max_items, len(batch["robot"]))
    fig, axes = plt.subplots(n, len(slots) + 1, figsize=(3 * (len(slots) + 1), 2.4 * n), squeeze=False)
    for i in range(n):
        for j, slot in enumerate(slots):
            ax = axes[i, j]
            ax.imshow(batch["images"][slot][i].numpy())
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(f"{slot}{'' if batch['image_masks'][slot][i] else ' (absent)'}", fontsize=8)
        ax = axes[i, -1]
        acts = batch["actions"][i].numpy()
        real = batch["action_dim_mask"][i].numpy()
        pad = batch["action_is_pad"][i].numpy()
        ax.plot(acts[:, real], linewidth=1)
        if pad.any():
            ax.axvspan(int(np.argmax(pad)), len(pad) - 1, color="0.85", label="past episode end")
            ax.legend(fontsize=6, loc="lower left")
        ax.set_ylim(-1.6, 1.6)
        ax.set_title(f"A_r: {int(real.sum())} of 32 dims, H={len(acts)}", fontsize=8)
        axes[i, 0].set_ylabel(
            f"{batch['robot'][i]}\nep {int(batch['episode_index'][i])} t={int(batch['frame_index'][i])}", fontsize=8
        )
    fig.suptitle("one batch of single-robot tuples (each row: one robot's own views and action chunk)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def plot_timeline(team: TeamDataset, episode: int, path: Path) -> None:
    """Each robot's gripper command and end-effector x on the shared clock: frames at their own rates."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax0, ax1) = plt.subplots(2, 1, figsize=(8, 4.5), sharex=True)
    for r in team.robots:
        ep = r.dataset.episode(episode)
        t = team.start_time(episode, r.name) + ep.timestamps
        g = r.spec.action_names.index("gripper")
        x = r.spec.action_names.index("ee_x")
        ax0.step(t, ep.action[:, g], where="post", label=f"{r.name} ({r.fps} Hz)")
        ax1.plot(t, ep.action[:, x], ".", markersize=3, label=f"{r.name} ({r.fps} Hz)")
    ax0.set_ylabel("gripper (1 = closed)")
    ax1.set_ylabel("ee_x command (m)")
    ax1.set_xlabel("shared clock (s)")
    ax0.legend(fontsize=8)
    ax0.set_title(
        f"team episode {episode}: each robot's own stream, aligned by the manifest's start times", fontsize=10
    )
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def run_tour(
    out: Path, *, episodes: int = 8, batch_size: int = 32, num_workers: int = 2, console: Console | None = None
) -> dict:
    console = console or Console()
    out = Path(out)
    _prepare(out)
    timings: dict[str, float] = {}

    t = time.perf_counter()
    root = write_synthetic_team(out / "team", episodes=episodes, seconds=4.0, image_size=64, seed=0)
    timings["record_s"] = time.perf_counter() - t
    console.print(f"[bold]1. recorded[/] {episodes} team episodes -> {root} (one LeRobot v3.0 dataset per robot)")

    t = time.perf_counter()
    report = validate_team(root)
    timings["validate_s"] = time.perf_counter() - t
    console.print(
        f"[bold]2. validated[/] every stream ({sum(v['decoded_frames'] for v in report.robots.values())} "
        "frames decoded)"
    )

    team = TeamDataset(root)
    stats = compute_team_stats(team)
    save_stats(root / NORM_STATS_NAME, stats)
    console.print(f"[bold]3. norm stats[/] per robot -> {root / NORM_STATS_NAME}")

    ds = TeamTupleDataset(team, stats, TupleConfig(horizon=50, image_hw=(64, 64)))
    ds.preload(show_progress=False)
    loader = make_dataloader(
        ds, batch_size=batch_size, weighting="balanced", num_samples=batch_size * 8, num_workers=num_workers, seed=0
    )
    t = time.perf_counter()
    seen: Counter[str] = Counter()
    first = None
    for batch in loader:
        first = first or batch
        seen.update(batch["robot"])
    timings["batches_s"] = time.perf_counter() - t
    assert first is not None
    shares = loader.sampler.shares()
    table = Table(title=f"4. robot sampler (balanced): {len(ds)} pooled tuples, {sum(seen.values())} drawn")
    for col in ("robot", "Hz", "tuples", "expected share", "drawn share", "prompt c_r"):
        table.add_column(col)
    for r in team.robots:
        table.add_row(
            r.name,
            str(r.fps),
            str(ds.robot_counts()[r.name]),
            f"{shares[r.name]:.1%}",
            f"{seen[r.name] / sum(seen.values()):.1%}",
            r.prompt,
        )
    console.print(table)
    shapes = {k: tuple(v.shape) for k, v in first.items() if hasattr(v, "shape")}
    shapes.update({f"images.{k}": tuple(v.shape) for k, v in first["images"].items()})
    console.print("batch: " + ", ".join(f"{k} {v}" for k, v in shapes.items()))

    central = {
        mode: len(CentralizedTeamDataset(team, stats, CentralizedConfig(rate=mode, horizon=25, image_hw=(64, 64))))
        for mode in ("downsample", "upsample")
    }
    console.print(
        f"[bold]5. centralized view[/]: {central['downsample']} team samples at 15 Hz (downsample), "
        f"{central['upsample']} at 30 Hz (upsample)"
    )

    plot_batch(first, out / "batch.png")
    plot_timeline(team, 0, out / "timeline.png")
    summary = {
        "team": str(root),
        "tuples": len(ds),
        "robot_counts": ds.robot_counts(),
        "shares": shares,
        "drawn": dict(seen),
        "centralized_samples": central,
        "timings_s": timings,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    console.print(f"[bold]6. pictures[/]: {out / 'batch.png'}, {out / 'timeline.png'}; summary: {out / 'summary.json'}")
    return summary
