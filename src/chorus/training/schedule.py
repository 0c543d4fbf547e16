"""Learning-rate schedule: linear warmup to the peak, then cosine decay to a floor (openpi's shape).

>>> lr = warmup_cosine(peak=1.0, warmup=10, decay_steps=110, floor=0.1)
>>> round(lr(0), 4), lr(10), round(lr(60), 4), lr(110), lr(500)
(0.0909, 1.0, 0.55, 0.1, 0.1)
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

from chorus.training.config import OptimConfig


def warmup_cosine(*, peak: float, warmup: int, decay_steps: int, floor: float) -> Callable[[int], float]:
    """lr(step): from peak/(warmup+1) up to ``peak`` at ``warmup``, cosine down to ``floor`` at
    ``decay_steps`` (counted from step 0, warmup included), constant after."""

    def lr(step: int) -> float:
        if step < warmup:
            start = peak / (warmup + 1)
            return start + (peak - start) * step / warmup
        span = max(decay_steps - warmup, 1)
        p = min((step - warmup) / span, 1.0)
        return floor + (peak - floor) * 0.5 * (1.0 + math.cos(math.pi * p))

    return lr


def make_optimizer(params: list[torch.nn.Parameter], cfg: OptimConfig) -> torch.optim.AdamW:
    return torch.optim.AdamW(
        params, lr=cfg.peak_lr, betas=(cfg.b1, cfg.b2), eps=cfg.eps, weight_decay=cfg.weight_decay, foreach=False
    )


def make_scheduler(optimizer: torch.optim.Optimizer, cfg: OptimConfig) -> torch.optim.lr_scheduler.LambdaLR:
    lr = warmup_cosine(peak=cfg.peak_lr, warmup=cfg.warmup_steps, decay_steps=cfg.decay_steps, floor=cfg.decay_lr)
    return torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: lr(s) / cfg.peak_lr)
