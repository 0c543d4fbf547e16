"""Train one robot's diffusion policy from scratch, and save it as a self-contained checkpoint.

A checkpoint directory holds ``metrics.jsonl`` (the loss as it trains), ``model.safetensors`` (the EMA
weights, as diffusion_policy deploys),
``diffusion.json`` (network config, the robot's card and embodiment, its norm stats, the training
settings and losses) and ``COMPLETE`` once both are written. ``chorus.baselines.diffusion.policy``
serves it through the same server and clients as CHORUS.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

from chorus.baselines.diffusion.data import robot_datasets
from chorus.baselines.diffusion.model import DiffusionConfig, DiffusionPolicy
from chorus.checkpoint import COMPLETE, RobotCard
from chorus.console import console, progress
from chorus.data.stats import ArrayStats, RobotStats
from chorus.errors import ChorusError
from chorus.training.schedule import warmup_cosine
from chorus.transforms import MIN_SCALE

FORMAT = "chorus.diffusion/v1"
META = "diffusion.json"
WEIGHTS = "model.safetensors"
METRICS = "metrics.jsonl"


@dataclass(frozen=True)
class DiffusionTrainConfig:
    """diffusion_policy's recipe (AdamW, warmup + cosine, EMA, DDPM 100 steps), sized for a CPU."""

    steps: int = 2000
    batch_size: int = 32
    lr: float = 3e-4
    weight_decay: float = 1e-6
    warmup_steps: int = 100
    ema_decay: float = 0.995
    n_obs_steps: int = 2
    image_size: int = 64
    horizon: int = 16  # actions per predicted chunk (a multiple of 4: the U-Net halves it twice)
    augment_shift: int = 4  # random-shift augmentation, pixels (the same shift for a sample's history)
    val_fraction: float = 0.1
    seed: int = 0
    log_every: int = 50
    #: Normalisation floor (data units): dims whose spread is below it are only shifted (``Normalizer``);
    #: recorded in the checkpoint and used when serving.
    min_spread: float = MIN_SCALE


def chunk_horizon(hz: float, execution_s: float) -> int:
    """A chunk that covers the executed actions plus a few ticks of latency, rounded up to a multiple of 8."""
    from chorus_client.executor import execution_chunk

    return 8 * math.ceil((execution_chunk(hz, execution_s) + 4) / 8)


def shift_images(images: dict[str, torch.Tensor], pad: int, gen: torch.Generator) -> dict[str, torch.Tensor]:
    """Random shift per sample of (B, n, 3, S, S) images: pad by edge pixels, crop back."""
    if pad <= 0:
        return images
    out = {}
    for cam, x in images.items():
        b, n, c, h, w = x.shape
        padded = torch.nn.functional.pad(x.flatten(0, 1), (pad, pad, pad, pad), mode="replicate").view(
            b, n, c, h + 2 * pad, w + 2 * pad
        )
        off = torch.randint(0, 2 * pad + 1, (b, 2), generator=gen)
        out[cam] = torch.stack([padded[i, :, :, oy : oy + h, ox : ox + w] for i, (oy, ox) in enumerate(off.tolist())])
    return out


def _batches(ds, batch_size: int, steps: int, gen: torch.Generator):
    from torch.utils.data import DataLoader, RandomSampler

    sampler = RandomSampler(ds, replacement=True, num_samples=steps * batch_size, generator=gen)
    return iter(DataLoader(ds, batch_size=batch_size, sampler=sampler, num_workers=0))


def train_diffusion(
    data: str | Path, robot: str, out: str | Path, config: DiffusionTrainConfig = DiffusionTrainConfig()
) -> Path:
    """Train ``robot``'s policy on its own tuples of the team in ``data``; -> the checkpoint directory."""
    if config.steps < 1 or config.batch_size < 1:
        raise ChorusError("steps and batch_size must be at least 1")
    if config.horizon % 4:
        raise ChorusError(f"horizon must be a multiple of 4 (the U-Net halves it twice), got {config.horizon}")
    out = Path(out)
    torch.manual_seed(config.seed)
    train, val, stats = robot_datasets(
        data,
        robot,
        horizon=config.horizon,
        image_size=config.image_size,
        n_obs_steps=config.n_obs_steps,
        val_fraction=config.val_fraction,
        seed=config.seed,
        min_spread=config.min_spread,
    )
    train.tuples.preload(show_progress=True)
    spec = train.spec
    mcfg = DiffusionConfig.cpu(
        action_dim=spec.action_dim,
        state_dim=spec.state_dim,
        cameras=tuple(c.name for c in spec.cameras),
        image_size=config.image_size,
        n_obs_steps=config.n_obs_steps,
        horizon=config.horizon,
    )
    model = DiffusionPolicy(mcfg)
    ema = AveragedModel(model, multi_avg_fn=get_ema_multi_avg_fn(config.ema_decay), use_buffers=True)
    opt = torch.optim.AdamW(model.parameters(), lr=config.lr, betas=(0.95, 0.999), weight_decay=config.weight_decay)
    lr = warmup_cosine(peak=config.lr, warmup=config.warmup_steps, decay_steps=config.steps, floor=0.0)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr(s) / config.lr)
    gen = torch.Generator().manual_seed(config.seed)
    n_params = sum(p.numel() for p in model.parameters())
    console.print(
        f"diffusion policy for '{robot}': {n_params:,} parameters, {len(train)} samples, {config.steps} steps"
    )
    losses: list[tuple[int, float]] = []
    out.mkdir(parents=True, exist_ok=True)
    (out / COMPLETE).unlink(missing_ok=True)
    (out / METRICS).unlink(missing_ok=True)
    t0 = time.perf_counter()
    running = 0.0
    with progress() as bar:
        job = bar.add_task(f"train diffusion {robot}", total=config.steps)
        for step, batch in enumerate(_batches(train, config.batch_size, config.steps, gen)):
            images = shift_images(batch["images"], config.augment_shift, gen)
            loss = model.compute_loss(images, batch["state"], batch["actions"], batch["action_is_pad"]).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            opt.step()
            sched.step()
            ema.update_parameters(model)
            running += loss.item()
            if (step + 1) % config.log_every == 0 or step + 1 == config.steps:
                k = (step + 1) % config.log_every or config.log_every
                losses.append((step + 1, running / k))
                running = 0.0
                with (out / METRICS).open("a") as f:  # follow a long run: tail -f METRICS
                    f.write(json.dumps({"step": step + 1, "loss": losses[-1][1], "lr": sched.get_last_lr()[0]}) + "\n")
                bar.update(job, description=f"train diffusion {robot} loss {losses[-1][1]:.4f}")
            bar.advance(job)
    seconds = time.perf_counter() - t0
    val_loss = _val_loss(ema.module, val, config) if val is not None else None
    r = train.tuples.team.robot(robot)
    card = RobotCard(r.name, r.spec, r.entry.role, r.identity, r.task)
    meta = {
        "format": FORMAT,
        "model": dataclasses.asdict(mcfg),
        "robot": card.to_json(),
        "stats": {"state": stats.state.to_json(), "action": stats.action.to_json()},
        "train": dataclasses.asdict(config),
        "data": str(data),
        "losses": losses,
        "val_loss": val_loss,
        "train_s": seconds,
        "parameters": n_params,
    }
    save_file({k: v.contiguous() for k, v in ema.module.state_dict().items()}, str(out / WEIGHTS))
    (out / META).write_text(json.dumps(meta, indent=2) + "\n")
    (out / COMPLETE).write_text("")
    val_txt = f", val {val_loss:.4f}" if val_loss is not None else ""
    console.print(f"   {robot}: {config.steps} steps in {seconds:.0f} s, loss {losses[-1][1]:.4f}{val_txt} -> {out}")
    return out


@torch.no_grad()
def _val_loss(model: DiffusionPolicy, val, config: DiffusionTrainConfig, batches: int = 4) -> float:
    """Mean denoising loss on fixed validation samples, fixed noise and diffusion steps."""
    gen = torch.Generator().manual_seed(12345)
    total, n = 0.0, 0
    for batch in _batches(val, config.batch_size, batches, gen):
        noise = torch.randn(batch["actions"].shape, generator=gen)
        t = torch.randint(0, model.cfg.train_steps, (len(noise),), generator=gen)
        total += float(model.compute_loss(batch["images"], batch["state"], batch["actions"], batch["action_is_pad"],
                                          noise=noise, t=t).sum())  # fmt: skip
        n += len(noise)
    return total / max(n, 1)


def is_diffusion_checkpoint(path: str | Path) -> bool:
    return (Path(path) / META).is_file()


def finished_with(path: str | Path, data: str | Path, config: DiffusionTrainConfig) -> bool:
    """``path`` holds a complete checkpoint trained on ``data`` with exactly ``config``: a multi-robot run
    interrupted after some robots need not train those again."""
    path = Path(path)
    if not (path / COMPLETE).is_file():
        return False
    try:
        meta = json.loads((path / META).read_text())
    except (OSError, json.JSONDecodeError):
        return False
    return meta.get("train") == dataclasses.asdict(config) and meta.get("data") == str(data)


def load_diffusion(path: str | Path) -> tuple[DiffusionPolicy, RobotCard, RobotStats, dict[str, Any]]:
    """A saved policy, its robot card and norm stats; one-line errors for an incomplete or foreign directory."""
    path = Path(path)
    if not (path / COMPLETE).is_file():
        raise ChorusError(f"{path}: not a complete diffusion-policy checkpoint (no {COMPLETE} marker)")
    try:
        meta = json.loads((path / META).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ChorusError(f"{path / META}: unreadable ({e})") from None
    if meta.get("format") != FORMAT:
        raise ChorusError(f"{path / META}: expected format '{FORMAT}', got {meta.get('format')!r}")
    m = dict(meta["model"])
    for k in ("cameras", "encoder_channels", "unet_channels"):
        m[k] = tuple(m[k])
    model = DiffusionPolicy(DiffusionConfig(**m))
    model.load_state_dict(load_file(str(path / WEIGHTS)))
    model.eval()
    card = RobotCard.from_json(meta["robot"])
    where = str(path / META)
    stats = RobotStats(
        ArrayStats.from_json(meta["stats"]["state"], where), ArrayStats.from_json(meta["stats"]["action"], where)
    )
    return model, card, stats, meta
