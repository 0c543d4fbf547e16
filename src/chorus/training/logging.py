"""Training metrics: ``metrics.jsonl`` always, TensorBoard event files, and wandb when asked for."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from chorus.console import err_console
from chorus.errors import ChorusError

METRICS_FILE = "metrics.jsonl"


class MetricsLogger:
    """Rank 0 only. ``log(step, {"train/loss": ..., "val/kinova": ...})``."""

    def __init__(self, run: Path, *, config: dict[str, Any], wandb: bool = False, resume: bool = False) -> None:
        self.path = run / METRICS_FILE
        self._file = self.path.open("a" if resume else "w")
        self._tb = None
        try:
            from tensorboardX import SummaryWriter

            self._tb = SummaryWriter(str(run / "tensorboard"))
        except ImportError:
            err_console.print("note: tensorboardX is not installed; metrics go to metrics.jsonl only")
        self._wandb = None
        if wandb:
            try:
                import wandb as wb
            except ImportError:
                raise ChorusError("--wandb needs the wandb package (pip install wandb)") from None
            self._wandb = wb.init(project="chorus", name=f"{config['name']}/{config['exp_name']}", config=config)

    def log(self, step: int, values: dict[str, float]) -> None:
        self._file.write(json.dumps({"step": step, **values}) + "\n")
        self._file.flush()
        if self._tb is not None:
            for k, v in values.items():
                self._tb.add_scalar(k, v, step)
        if self._wandb is not None:
            self._wandb.log(values, step=step)

    def close(self) -> None:
        self._file.close()
        if self._tb is not None:
            self._tb.close()
        if self._wandb is not None:
            self._wandb.finish()


def read_metrics(path: str | Path) -> list[dict[str, Any]]:
    """Rows of a metrics.jsonl; after a resume, a step logged twice keeps its last row."""
    rows: dict[tuple[int, frozenset[str]], dict[str, Any]] = {}
    for line in Path(path).read_text().splitlines():
        if line.strip():
            row = json.loads(line)
            rows[(row["step"], frozenset(row))] = row
    return sorted(rows.values(), key=lambda r: r["step"])


def plot_loss_curve(metrics: str | Path, out: str | Path, title: str = "") -> Path:
    """Training loss (and per-robot validation loss) against step, log scale, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_metrics(metrics)
    fig, ax = plt.subplots(figsize=(7, 4), dpi=110)
    train = [(r["step"], r["train/loss"]) for r in rows if "train/loss" in r]
    if train:
        ax.plot(*zip(*train, strict=True), label="train", lw=1.2, color="0.3")
    keys = sorted({k for r in rows for k in r if k.startswith("val/")})
    for k in keys:
        pts = [(r["step"], r[k]) for r in rows if k in r]
        ax.plot(*zip(*pts, strict=True), marker="o", ms=3, lw=1, label=k)
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("flow-matching loss")
    ax.set_title(title)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out)
    plt.close(fig)
    return out
