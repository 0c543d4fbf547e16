"""Analytic cost of one query: parameters, context length and matmul FLOPs (2·m·n·k per matmul).

A query = the vision tower on every camera, the VLM over the prefix once (filling the KV cache), then
``num_steps`` passes of the action expert over the H action tokens attending to prefix + actions.
Norms, RoPE, softmax and elementwise work are left out (a few percent at these widths).

>>> from chorus.models.config import get_model_config
>>> q = query_cost(get_model_config("pi05"), cameras=2, prompt_tokens=200)
>>> q.prefix_tokens, round(q.total / 1e12, 1)
(712, 3.7)
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from chorus.models.config import GemmaConfig, Pi05Config, VisionConfig


def _vit_layer(cfg: VisionConfig, n: int) -> int:
    w = cfg.width
    return 4 * 2 * n * w * w + 2 * 2 * n * n * w + 2 * 2 * n * w * cfg.mlp_dim


def _gemma_layer(cfg: GemmaConfig, queries: int, keys: int) -> int:
    d, qd, kvd = cfg.width, cfg.num_heads * cfg.head_dim, cfg.num_kv_heads * cfg.head_dim
    proj = 2 * queries * d * qd * 2 + 2 * 2 * queries * d * kvd  # q and o; k and v
    attn = 2 * 2 * queries * keys * qd  # scores and weighted sum, over all query heads
    mlp = 3 * 2 * queries * d * cfg.mlp_dim
    return proj + attn + mlp


@dataclass(frozen=True)
class QueryCost:
    prefix_tokens: int  # image tokens of all cameras + prompt tokens
    vision: int  # FLOPs
    prefix: int  # VLM over the prefix, once per query
    expert_per_step: int
    steps: int

    @property
    def total(self) -> int:
        return self.vision + self.prefix + self.steps * self.expert_per_step


def query_cost(cfg: Pi05Config, *, cameras: int, prompt_tokens: int | None = None) -> QueryCost:
    n_img = cfg.vision.num_tokens
    prompt = cfg.max_token_len if prompt_tokens is None else prompt_tokens
    lp = cameras * n_img + prompt
    h = cfg.action_horizon
    vision = cameras * (cfg.vision.depth * _vit_layer(cfg.vision, n_img) + 2 * n_img * cfg.vision.width * cfg.vlm.width)
    prefix = cfg.vlm.depth * _gemma_layer(cfg.vlm, lp, lp)
    expert = cfg.expert.depth * _gemma_layer(cfg.expert, h, lp + h) + 2 * 2 * h * cfg.action_dim * cfg.expert.width
    return QueryCost(lp, vision, prefix, expert, cfg.num_steps)


def count_parameters(cfg: Pi05Config) -> dict[str, int]:
    """Exact parameter counts per module, from a model built on the meta device (no memory used)."""
    from chorus.models.pi05.model import Pi05Model
    from chorus.models.weights import parameter_counts

    with torch.device("meta"):
        return parameter_counts(Pi05Model(cfg))
