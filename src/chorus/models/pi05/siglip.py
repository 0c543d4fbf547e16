"""SigLIP vision tower (as used by PaliGemma, without the pooling head).

Names follow Hugging Face's ``SiglipVisionTransformer`` (``embeddings.patch_embedding``,
``encoder.layers.{i}.self_attn.q_proj``, ``mlp.fc1``, ``post_layernorm``...) so that a PaliGemma
checkpoint's ``vision_tower.vision_model.*`` loads by prefix.
"""

from __future__ import annotations

import itertools

import torch
import torch.nn.functional as F
import torch.utils.checkpoint
from torch import Tensor, nn

from chorus.models.config import VisionConfig

LN_EPS = 1e-6


class SiglipEmbeddings(nn.Module):
    def __init__(self, cfg: VisionConfig) -> None:
        super().__init__()
        chans = (3, *cfg.stem)
        # empty without a stem: no parameters, so SigLIP checkpoints keep their keys
        self.stem = nn.ModuleList(
            nn.Conv2d(a, b, kernel_size=3, stride=2, padding=1) for a, b in itertools.pairwise(chans)
        )
        k = cfg.patch_kernel
        self.patch_embedding = nn.Conv2d(chans[-1], cfg.width, kernel_size=k, stride=k)
        self.position_embedding = nn.Embedding(cfg.num_tokens, cfg.width)

    def forward(self, images: Tensor) -> Tensor:
        """(B, 3, S, S) in [-1, 1] -> (B, S²/p², W)."""
        x = images.to(self.patch_embedding.weight.dtype)
        for conv in self.stem:
            x = F.gelu(conv(x), approximate="tanh")  # (B, C_i, S/2^i, S/2^i)
        x = self.patch_embedding(x)  # (B, W, S/p, S/p)
        x = x.flatten(2).transpose(1, 2)
        return x + self.position_embedding.weight[None]


class SiglipAttention(nn.Module):
    def __init__(self, cfg: VisionConfig) -> None:
        super().__init__()
        self.num_heads = cfg.num_heads
        self.q_proj = nn.Linear(cfg.width, cfg.width)
        self.k_proj = nn.Linear(cfg.width, cfg.width)
        self.v_proj = nn.Linear(cfg.width, cfg.width)
        self.out_proj = nn.Linear(cfg.width, cfg.width)

    def forward(self, x: Tensor) -> Tensor:
        b, t, w = x.shape
        h = self.num_heads

        def heads(y: Tensor) -> Tensor:
            return y.view(b, t, h, w // h).transpose(1, 2)  # (B, h, T, w/h)

        out = F.scaled_dot_product_attention(heads(self.q_proj(x)), heads(self.k_proj(x)), heads(self.v_proj(x)))
        return self.out_proj(out.transpose(1, 2).reshape(b, t, w))


class SiglipMLP(nn.Module):
    def __init__(self, cfg: VisionConfig) -> None:
        super().__init__()
        self.fc1 = nn.Linear(cfg.width, cfg.mlp_dim)
        self.fc2 = nn.Linear(cfg.mlp_dim, cfg.width)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(F.gelu(self.fc1(x), approximate="tanh"))


class SiglipLayer(nn.Module):
    def __init__(self, cfg: VisionConfig) -> None:
        super().__init__()
        self.layer_norm1 = nn.LayerNorm(cfg.width, eps=LN_EPS)
        self.self_attn = SiglipAttention(cfg)
        self.layer_norm2 = nn.LayerNorm(cfg.width, eps=LN_EPS)
        self.mlp = SiglipMLP(cfg)

    def forward(self, x: Tensor) -> Tensor:
        x = x + self.self_attn(self.layer_norm1(x))
        return x + self.mlp(self.layer_norm2(x))


class SiglipEncoder(nn.Module):
    def __init__(self, cfg: VisionConfig) -> None:
        super().__init__()
        self.layers = nn.ModuleList(SiglipLayer(cfg) for _ in range(cfg.depth))


class SiglipVisionTower(nn.Module):
    """Images (B, 3, S, S) in [-1, 1] -> patch features (B, num_tokens, width)."""

    def __init__(self, cfg: VisionConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.embeddings = SiglipEmbeddings(cfg)
        self.encoder = SiglipEncoder(cfg)
        self.post_layernorm = nn.LayerNorm(cfg.width, eps=LN_EPS)

    def forward(self, images: Tensor, *, checkpoint: bool = False, preserve_rng: bool = True) -> Tensor:
        """``checkpoint``: keep only each layer's input for backward and run the layer again for it
        (``preserve_rng``: replaying the random state, needed only with dropout active)."""
        x = self.embeddings(images)  # float32 (the patch embedding stays fp32 in bf16 models)
        x = x.to(self.post_layernorm.weight.dtype)
        for layer in self.encoder.layers:
            if checkpoint and torch.is_grad_enabled():
                x = torch.utils.checkpoint.checkpoint(layer, x, use_reentrant=False, preserve_rng_state=preserve_rng)
            else:
                x = layer(x)
        return self.post_layernorm(x)
