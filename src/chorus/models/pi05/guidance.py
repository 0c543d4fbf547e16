"""Real-time chunking: the next chunk is sampled by guided inpainting of the one still executing
(Black, Galliker, Levine 2025, "Real-Time Execution of Action Chunking Flow Policies", Alg. 1).

A query carries what the robot's current chunk plans from the query's tick on (``target``, L ≤ H
actions, in the model's normalised space) and ``d``, the ticks the robot will execute before the new
chunk can start (its measured inference delay). The soft mask over the horizon is

    W_i = 1                                 i < d           (frozen: executed during the delay)
    W_i = c_i (e^{c_i} - 1) / (e - 1)       d ≤ i < L,      c_i = (L - i) / (L - d + 1)
    W_i = 0                                 i ≥ L           (nothing planned there)

and each Euler step's velocity is corrected towards the target, ΠGDM-style, through the step's
prediction of the clean chunk. In the paper's time (τ = 0 noise, 1 data; here t = 1 - τ, the flow
x_t = t·ε + (1 - t)·a and v = ε - a, so â = x_t - t·v):

    g = (∂â/∂x_t)^T [W ⊙ (target - â)]       one vector-Jacobian product through the action expert
    v ← v - min(β, (1 - τ) / (τ · r²)) · g,   r² = (1 - τ)² / (τ² + (1 - τ)²)

with β the maximum guidance weight (the paper's 5). β = 0 is the plain sampler. The first d actions
of the result are then set to the target exactly: they are what the robot executes meanwhile.
Queries without a target (L = 0) get W = 0 and are sampled as without guidance, in the same batch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

#: The paper's maximum guidance weight β.
MAX_GUIDANCE = 5.0


def soft_mask(delay: int, overlap: int, horizon: int) -> Tensor:
    """(horizon,) float32 weights W for a frozen prefix of ``delay`` actions and ``overlap`` planned ones."""
    if not 0 <= delay <= overlap <= horizon:
        raise ValueError(f"need 0 <= delay ({delay}) <= overlap ({overlap}) <= horizon ({horizon})")
    w = torch.zeros(horizon)
    w[:delay] = 1.0
    i = torch.arange(delay, overlap, dtype=torch.float32)
    c = (overlap - i) / (overlap - delay + 1)
    w[delay:overlap] = c * (torch.exp(c) - 1.0) / (math.e - 1.0)
    return w


@dataclass(frozen=True)
class Inpainting:
    """Per batch element: the target chunk and its weights; ``delay`` actions of it are frozen."""

    target: Tensor  # (B, H, A) normalised, padded; anything where weights are 0
    weights: Tensor  # (B, H, A): soft_mask per element, times its action-dim mask
    delay: Tensor  # (B,) long
    max_guidance: float = MAX_GUIDANCE

    def guidance_weight(self, t: float) -> float:
        """min(β, (1 - τ) / (τ r²)) at flow time t (τ = 1 - t); β at the pure-noise start."""
        tau = 1.0 - t
        if tau <= 0.0:
            return self.max_guidance
        r2 = (1.0 - tau) ** 2 / (tau**2 + (1.0 - tau) ** 2)
        if r2 == 0.0:
            return self.max_guidance
        return min(self.max_guidance, (1.0 - tau) / (tau * r2))

    def freeze(self, x: Tensor) -> Tensor:
        """x (B, H, A) with each element's first ``delay`` actions set to its target."""
        h = x.shape[1]
        keep = torch.arange(h, device=x.device)[None, :] < self.delay.to(x.device)[:, None]  # (B, H)
        return torch.where(keep[..., None], self.target.to(x), x)
