"""Gemma decoder pieces: RMSNorm x·(1+scale) (or adaptive), GeGLU MLP, multi-query attention projections, RoPE.

Module and parameter names follow Hugging Face's Gemma (``layers.{i}.self_attn.q_proj``,
``mlp.gate_proj``, ``input_layernorm``...) so real checkpoints map onto them by a prefix alone. A stream
never runs attention by itself: the joint attention over both streams lives in ``attention.py``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from chorus.models.config import GemmaConfig

RMS_EPS = 1e-6


class RMSNorm(nn.Module):
    """Gemma's RMSNorm, or π0.5's adaRMSNorm when ``cond_dim`` is given.

    plain:    y = x / rms(x) * (1 + weight)                  -> (y, None)
    adaptive: scale, shift, gate = dense(cond);  y = x / rms(x) * (1 + scale) + shift   -> (y, gate)
    The dense layer starts at zero, so an untrained adaptive norm is a plain norm with an all-zero gate
    on the residual it feeds. Statistics are computed in float32 whatever the input dtype.
    """

    def __init__(self, dim: int, cond_dim: int | None = None) -> None:
        super().__init__()
        self.dim = dim
        if cond_dim is None:
            self.weight = nn.Parameter(torch.zeros(dim))
            self.dense = None
        else:
            self.dense = nn.Linear(cond_dim, 3 * dim)
            nn.init.zeros_(self.dense.weight)
            nn.init.zeros_(self.dense.bias)

    def forward(self, x: Tensor, cond: Tensor | None = None) -> tuple[Tensor, Tensor | None]:
        dtype = x.dtype
        xf = x.float()
        normed = xf * torch.rsqrt(xf.square().mean(-1, keepdim=True) + RMS_EPS)
        if self.dense is None:
            return (normed * (1.0 + self.weight.float())).to(dtype), None
        if cond is None:
            raise ValueError("an adaptive RMSNorm needs its conditioning vector")
        scale, shift, gate = (
            self.dense(cond.to(self.dense.weight.dtype)).unsqueeze(1).chunk(3, dim=-1)
        )  # each (B, 1, D)
        return (normed * (1.0 + scale.float()) + shift.float()).to(dtype), gate.to(dtype)


def gated_residual(x: Tensor, y: Tensor, gate: Tensor | None) -> Tensor:
    return x + y if gate is None else x + y * gate


class GemmaMLP(nn.Module):
    """GeGLU: down(gelu_tanh(gate(x)) * up(x))."""

    def __init__(self, width: int, mlp_dim: int) -> None:
        super().__init__()
        self.gate_proj = nn.Linear(width, mlp_dim, bias=False)
        self.up_proj = nn.Linear(width, mlp_dim, bias=False)
        self.down_proj = nn.Linear(mlp_dim, width, bias=False)

    def forward(self, x: Tensor) -> Tensor:
        return self.down_proj(F.gelu(self.gate_proj(x), approximate="tanh") * self.up_proj(x))


class GemmaAttention(nn.Module):
    """The projections of one stream's attention; the attention itself is shared with the other stream."""

    def __init__(self, cfg: GemmaConfig) -> None:
        super().__init__()
        self.num_heads, self.num_kv_heads, self.head_dim = cfg.num_heads, cfg.num_kv_heads, cfg.head_dim
        self.q_proj = nn.Linear(cfg.width, cfg.num_heads * cfg.head_dim, bias=False)
        self.k_proj = nn.Linear(cfg.width, cfg.num_kv_heads * cfg.head_dim, bias=False)
        self.v_proj = nn.Linear(cfg.width, cfg.num_kv_heads * cfg.head_dim, bias=False)
        self.o_proj = nn.Linear(cfg.num_heads * cfg.head_dim, cfg.width, bias=False)

    def qkv(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(B, T, D) -> q (B, N, T, hd), k and v (B, K, T, hd)."""
        b, t, _ = x.shape
        q = self.q_proj(x).view(b, t, self.num_heads, self.head_dim).transpose(1, 2)
        k = self.k_proj(x).view(b, t, self.num_kv_heads, self.head_dim).transpose(1, 2)
        v = self.v_proj(x).view(b, t, self.num_kv_heads, self.head_dim).transpose(1, 2)
        return q, k, v


class GemmaLayer(nn.Module):
    def __init__(self, cfg: GemmaConfig, cond_dim: int | None) -> None:
        super().__init__()
        self.input_layernorm = RMSNorm(cfg.width, cond_dim)
        self.self_attn = GemmaAttention(cfg)
        self.post_attention_layernorm = RMSNorm(cfg.width, cond_dim)
        self.mlp = GemmaMLP(cfg.width, cfg.mlp_dim)


class GemmaStream(nn.Module):
    """One decoder stack without its attention kernel: token embedding (VLM only), layers, final norm.

    ``adaptive=True`` makes every norm (both pre-norms of each layer and the final one) an adaRMSNorm
    conditioned on a vector of the stream's width: π0.5's action expert.
    """

    def __init__(self, cfg: GemmaConfig, *, vocab_size: int | None, adaptive: bool) -> None:
        super().__init__()
        self.cfg = cfg
        cond_dim = cfg.width if adaptive else None
        self.embed_tokens = nn.Embedding(vocab_size, cfg.width) if vocab_size else None
        self.layers = nn.ModuleList(GemmaLayer(cfg, cond_dim) for _ in range(cfg.depth))
        self.norm = RMSNorm(cfg.width, cond_dim)


def rope_cos_sin(positions: Tensor, head_dim: int, theta: float) -> tuple[Tensor, Tensor]:
    """positions (B, T) int -> cos, sin (B, 1, T, head_dim) float32, Hugging Face's half-split layout."""
    inv_freq = 1.0 / theta ** (torch.arange(0, head_dim, 2, device=positions.device, dtype=torch.float32) / head_dim)
    freqs = positions.float()[..., None] * inv_freq  # (B, T, hd/2)
    emb = torch.cat([freqs, freqs], dim=-1)[:, None]  # (B, 1, T, hd)
    return emb.cos(), emb.sin()


def apply_rope(x: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """x (B, N, T, hd): rotate pairs (i, i + hd/2) by the position's angles."""
    x1, x2 = x.chunk(2, dim=-1)
    rotated = torch.cat([-x2, x1], dim=-1)
    return (x.float() * cos + rotated.float() * sin).to(x.dtype)
