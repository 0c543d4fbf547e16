"""The decentralized diffusion-policy baseline (Chi et al. 2023), from scratch, one per robot.

Per robot: every camera of the last ``n_obs_steps`` frames goes through a ResNet-style encoder (its own
per camera; GroupNorm, as diffusion_policy swaps BatchNorm out) ending in a spatial softmax (expected
2-D keypoint positions); the features of all cameras and steps plus the robot's state form the global
condition of a conditional 1-D U-Net that predicts the noise of an action chunk, with FiLM (per-channel
scale and bias) from the condition and the diffusion step in every residual block. DDPM training with
100 steps (squared-cosine schedule, epsilon prediction), DDIM sampling with fewer steps.

Sized to train on a CPU (``DiffusionConfig.cpu()``); the paper's sizes are the defaults of the original.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor, nn


@dataclass(frozen=True)
class DiffusionConfig:
    action_dim: int
    state_dim: int
    cameras: tuple[str, ...]
    image_size: int = 64  # square input (frames are resized to it)
    n_obs_steps: int = 2
    horizon: int = 16  # predicted actions per chunk
    encoder_channels: tuple[int, ...] = (32, 64, 128)  # ResNet stages (two basic blocks each)
    keypoints: int = 32  # spatial-softmax keypoints per camera
    unet_channels: tuple[int, ...] = (128, 256, 512)
    kernel_size: int = 5
    step_embed_dim: int = 128
    train_steps: int = 100  # DDPM
    sample_steps: int = 10  # DDIM
    groups: int = 8

    @classmethod
    def cpu(cls, **kw) -> DiffusionConfig:
        """A size that trains in minutes on two cores."""
        return cls(**{"encoder_channels": (16, 32, 64), "keypoints": 16, "unet_channels": (64, 128, 256), **kw})

    @property
    def cond_dim(self) -> int:
        return self.n_obs_steps * (len(self.cameras) * 2 * self.keypoints + self.state_dim)


# ------------------------------------------------------------------------------------------- vision
class BasicBlock(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int, groups: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.n1 = nn.GroupNorm(min(groups, cout), cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.n2 = nn.GroupNorm(min(groups, cout), cout)
        self.skip = (
            nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.GroupNorm(min(groups, cout), cout))
            if stride != 1 or cin != cout
            else nn.Identity()
        )

    def forward(self, x: Tensor) -> Tensor:
        y = F.relu(self.n1(self.conv1(x)))
        return F.relu(self.n2(self.conv2(y)) + self.skip(x))


class SpatialSoftmax(nn.Module):
    """(B, C, H, W) -> (B, 2K): per keypoint map, the softmax-weighted mean pixel position in [-1, 1]."""

    def __init__(self, channels: int, keypoints: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(channels, keypoints, 1)

    def forward(self, x: Tensor) -> Tensor:
        _, _, h, w = x.shape
        logits = self.proj(x).flatten(2)  # (B, K, H·W)
        attn = logits.softmax(dim=-1)
        ys = torch.linspace(-1, 1, h, device=x.device).repeat_interleave(w)
        xs = torch.linspace(-1, 1, w, device=x.device).repeat(h)
        return torch.cat([(attn * xs).sum(-1), (attn * ys).sum(-1)], dim=-1)  # (B, 2K)


class ImageEncoder(nn.Module):
    def __init__(self, cfg: DiffusionConfig) -> None:
        super().__init__()
        ch = cfg.encoder_channels
        layers: list[nn.Module] = [
            nn.Conv2d(3, ch[0], 5, 2, 2, bias=False),
            nn.GroupNorm(min(cfg.groups, ch[0]), ch[0]),
            nn.ReLU(),
        ]
        cin = ch[0]
        for i, c in enumerate(ch):
            layers += [BasicBlock(cin, c, 1 if i == 0 else 2, cfg.groups), BasicBlock(c, c, 1, cfg.groups)]
            cin = c
        self.trunk = nn.Sequential(*layers)
        self.pool = SpatialSoftmax(cin, cfg.keypoints)

    def forward(self, img: Tensor) -> Tensor:  # (B, 3, S, S) in [-1, 1] -> (B, 2K)
        return self.pool(self.trunk(img))


# ------------------------------------------------------------------------------------------- U-Net
def step_embedding(t: Tensor, dim: int) -> Tensor:
    """Sinusoidal embedding of the diffusion step (B,) -> (B, dim)."""
    half = dim // 2
    freqs = torch.exp(-math.log(10_000) * torch.arange(half, device=t.device) / (half - 1))
    args = t.float()[:, None] * freqs[None]
    return torch.cat([args.sin(), args.cos()], dim=-1)


class Conv1dBlock(nn.Sequential):
    def __init__(self, cin: int, cout: int, k: int, groups: int) -> None:
        super().__init__(nn.Conv1d(cin, cout, k, padding=k // 2), nn.GroupNorm(min(groups, cout), cout), nn.Mish())


class FiLMResBlock(nn.Module):
    """Two conv blocks; the condition sets a per-channel scale and bias after the first (FiLM)."""

    def __init__(self, cin: int, cout: int, cond: int, k: int, groups: int) -> None:
        super().__init__()
        self.b1, self.b2 = Conv1dBlock(cin, cout, k, groups), Conv1dBlock(cout, cout, k, groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond, 2 * cout))
        self.skip = nn.Conv1d(cin, cout, 1) if cin != cout else nn.Identity()

    def forward(self, x: Tensor, c: Tensor) -> Tensor:  # x (B, C, T), c (B, cond)
        scale, bias = self.film(c)[:, :, None].chunk(2, dim=1)
        y = self.b1(x) * scale + bias
        return self.b2(y) + self.skip(x)


class ConditionalUnet1D(nn.Module):
    def __init__(self, cfg: DiffusionConfig) -> None:
        super().__init__()
        e = cfg.step_embed_dim
        self.step_mlp = nn.Sequential(nn.Linear(e, 4 * e), nn.Mish(), nn.Linear(4 * e, e))
        cond = e + cfg.cond_dim
        chans = [cfg.action_dim, *cfg.unet_channels]
        k, g = cfg.kernel_size, cfg.groups
        self.down = nn.ModuleList()
        for i, (a, b) in enumerate(itertools.pairwise(chans)):
            last = i == len(chans) - 2
            self.down.append(
                nn.ModuleList(
                    [
                        FiLMResBlock(a, b, cond, k, g),
                        FiLMResBlock(b, b, cond, k, g),
                        nn.Identity() if last else nn.Conv1d(b, b, 3, 2, 1),
                    ]
                )
            )
        mid = chans[-1]
        self.mid = nn.ModuleList([FiLMResBlock(mid, mid, cond, k, g), FiLMResBlock(mid, mid, cond, k, g)])
        self.up = nn.ModuleList()
        rev = list(reversed(chans[1:]))
        for a, b in itertools.pairwise(rev):  # every up level upsamples; the first level's skip goes unused
            self.up.append(
                nn.ModuleList(
                    [
                        FiLMResBlock(2 * a, b, cond, k, g),
                        FiLMResBlock(b, b, cond, k, g),
                        nn.ConvTranspose1d(b, b, 4, 2, 1),
                    ]
                )
            )
        self.final = nn.Sequential(Conv1dBlock(chans[1], chans[1], k, g), nn.Conv1d(chans[1], cfg.action_dim, 1))
        self.embed_dim = e

    def forward(self, x: Tensor, t: Tensor, cond: Tensor) -> Tensor:  # x (B, T, A) -> noise (B, T, A)
        c = torch.cat([self.step_mlp(step_embedding(t, self.embed_dim)), cond], dim=-1)
        h = x.transpose(1, 2)
        skips = []
        for r1, r2, down in self.down:
            h = r2(r1(h, c), c)
            skips.append(h)
            h = down(h)
        for r in self.mid:
            h = r(h, c)
        for r1, r2, up in self.up:
            h = torch.cat([h, skips.pop()], dim=1)
            h = up(r2(r1(h, c), c))
        return self.final(h).transpose(1, 2)


# -------------------------------------------------------------------------------------- the schedule
def squared_cosine_betas(steps: int, s: float = 0.008) -> Tensor:
    """DDPM's 'squaredcos_cap_v2' schedule (Nichol & Dhariwal), betas capped at 0.999."""

    def abar(t: float) -> float:
        return math.cos((t / steps + s) / (1 + s) * math.pi / 2) ** 2

    return torch.tensor([min(1 - abar(i + 1) / abar(i), 0.999) for i in range(steps)], dtype=torch.float32)


@dataclass
class NoiseSchedule:
    steps: int
    alphas_cumprod: Tensor = field(init=False)

    def __post_init__(self) -> None:
        self.alphas_cumprod = torch.cumprod(1.0 - squared_cosine_betas(self.steps), dim=0)

    def add_noise(self, x0: Tensor, noise: Tensor, t: Tensor) -> Tensor:
        a = self.alphas_cumprod.to(x0.device)[t].view(-1, *([1] * (x0.ndim - 1)))
        return a.sqrt() * x0 + (1 - a).sqrt() * noise

    def ddim_timesteps(self, n: int) -> list[int]:
        return list(range(self.steps - 1, -1, -max(1, self.steps // n)))[:n]


class DiffusionPolicy(nn.Module):
    """``compute_loss(images, state, actions, action_is_pad) -> (B,)`` and ``sample(images, state)``.

    images: {camera: (B, n_obs_steps, 3, S, S) in [-1, 1]}, state: (B, n_obs_steps, state_dim) and actions
    (B, horizon, action_dim), both normalised to about [-1, 1] by the robot's own stats.
    """

    def __init__(self, cfg: DiffusionConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.encoders = nn.ModuleDict({c: ImageEncoder(cfg) for c in cfg.cameras})
        self.unet = ConditionalUnet1D(cfg)
        self.schedule = NoiseSchedule(cfg.train_steps)

    def condition(self, images: dict[str, Tensor], state: Tensor) -> Tensor:
        b, n = state.shape[:2]
        feats = [self.encoders[c](images[c].flatten(0, 1)).view(b, n, -1) for c in self.cfg.cameras]
        return torch.cat([*feats, state], dim=-1).flatten(1)  # (B, cond_dim)

    def compute_loss(
        self, images: dict[str, Tensor], state: Tensor, actions: Tensor, action_is_pad: Tensor | None = None,
        *, noise: Tensor | None = None, t: Tensor | None = None,
    ) -> Tensor:  # fmt: skip
        b = actions.shape[0]
        noise = torch.randn_like(actions) if noise is None else noise
        t = torch.randint(0, self.cfg.train_steps, (b,), device=actions.device) if t is None else t
        pred = self.unet(self.schedule.add_noise(actions, noise, t), t, self.condition(images, state))
        err = (pred - noise).square().mean(dim=-1)  # (B, T)
        if action_is_pad is None:
            return err.mean(dim=1)
        keep = (~action_is_pad).float()
        return (err * keep).sum(1) / keep.sum(1).clamp(min=1)

    @torch.no_grad()
    def sample(
        self, images: dict[str, Tensor], state: Tensor, *, noise: Tensor | None = None, noise_scale: float = 1.0
    ) -> Tensor:
        """DDIM (eta = 0) from pure noise -> (B, horizon, action_dim), normalised. ``noise_scale`` multiplies
        the drawn starting noise (0: deterministic); a given ``noise`` is used as it is."""
        cfg = self.cfg
        b = state.shape[0]
        if noise is None:
            noise = noise_scale * torch.randn(b, cfg.horizon, cfg.action_dim, device=state.device)
        x = noise
        cond = self.condition(images, state)
        ac = self.schedule.alphas_cumprod.to(state.device)
        ts = self.schedule.ddim_timesteps(cfg.sample_steps)
        for i, t in enumerate(ts):
            eps = self.unet(x, torch.full((b,), t, device=state.device, dtype=torch.long), cond)
            a_t = ac[t]
            a_prev = ac[ts[i + 1]] if i + 1 < len(ts) else torch.tensor(1.0, device=state.device)
            x0 = ((x - (1 - a_t).sqrt() * eps) / a_t.sqrt()).clamp(-1.5, 1.5)
            x = a_prev.sqrt() * x0 + (1 - a_prev).sqrt() * eps
        return x
