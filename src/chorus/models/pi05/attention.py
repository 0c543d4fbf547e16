"""Masks and the joint attention of π0.5: per layer, each stream projects its own tokens with its own
weights, one attention runs over the concatenated queries/keys/values, and outputs split back.

Block-causal masks follow big_vision's convention: ``ar`` (B, T) marks where a new block starts; a token
attends to every valid token whose running block count is not larger than its own. π0.5 uses
``ar = 0`` on the whole prefix (images + prompt: bidirectional) and ``ar = 1`` on the first action
token only (actions see the prefix and each other; the prefix never sees actions).

>>> import torch
>>> pad = torch.ones(1, 4, dtype=torch.bool)
>>> ar = torch.tensor([[0, 0, 1, 0]])
>>> make_attention_mask(pad, ar)[0].int().tolist()
[[1, 1, 0, 0], [1, 1, 0, 0], [1, 1, 1, 1], [1, 1, 1, 1]]
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from chorus.models.pi05.gemma import GemmaStream, apply_rope, gated_residual, rope_cos_sin

KVCache = list[tuple[Tensor, Tensor]]  # per layer: k, v (B, K, T, hd) after RoPE


def make_attention_mask(pad: Tensor, ar: Tensor) -> Tensor:
    """pad (B, T) bool (True = real token), ar (B, T) int/bool -> (B, T, T) bool [query, key]."""
    cum = ar.long().cumsum(dim=1)
    allowed = cum[:, None, :] <= cum[:, :, None]
    return allowed & pad[:, None, :] & pad[:, :, None]


def positions_from_pad(pad: Tensor, offset: Tensor | None = None) -> Tensor:
    """Positions = cumsum(pad) - 1 (padding does not advance them), shifted by ``offset`` (B, 1)."""
    pos = pad.long().cumsum(dim=1) - 1
    return pos if offset is None else pos + offset


def additive_mask(mask: Tensor, dtype: torch.dtype) -> Tensor:
    """(B, Tq, Tk) bool -> (B, 1, Tq, Tk) additive. A finite minimum (not -inf) keeps rows of padding
    queries, which see nothing, finite: their outputs are discarded but must not poison gradients."""
    return torch.where(mask, 0.0, torch.finfo(dtype).min).to(dtype)[:, None]


def _lin(layer: nn.Linear, x: Tensor) -> Tensor:
    return layer(x.to(layer.weight.dtype))


def attend(q: Tensor, k: Tensor, v: Tensor, mask: Tensor) -> Tensor:
    """q (B, N, Tq, hd), k/v (B, K, Tk, hd), mask (B, Tq, Tk) bool -> (B, Tq, N·hd).

    The additive mask is made in the queries' dtype: float32's minimum would round to -inf in bf16.
    """
    rep = q.shape[1] // k.shape[1]
    if rep > 1:
        k, v = k.repeat_interleave(rep, dim=1), v.repeat_interleave(rep, dim=1)
    add = additive_mask(mask, q.dtype)
    out = F.scaled_dot_product_attention(q, k.to(q.dtype), v.to(q.dtype), attn_mask=add)
    return out.transpose(1, 2).flatten(2)


def run_streams(
    streams: Sequence[GemmaStream],
    xs: Sequence[Tensor | None],
    conds: Sequence[Tensor | None],
    positions: Tensor,
    mask: Tensor,
    *,
    rope_theta: float,
    past: KVCache | None = None,
    keep_kv: bool = False,
) -> tuple[list[Tensor | None], KVCache | None]:
    """Run the decoder layers over any subset of streams in one sequence.

    xs: per stream (B, T_i, D_i) or None (stream absent). The present streams' tokens are concatenated in
    order; ``positions`` (B, ΣT_i) and ``mask`` (B, ΣT_i, T_past + ΣT_i) bool cover them. ``past``: cached
    keys/values of earlier tokens (the prefix) that every query may attend to subject to ``mask``.
    Returns each present stream's final-normed output and, with ``keep_kv``, this call's own keys/values.
    """
    live = [i for i, x in enumerate(xs) if x is not None]
    hs = {i: xs[i] for i in live}
    lengths = [hs[i].shape[1] for i in live]
    head_dim = streams[live[0]].cfg.head_dim
    cos, sin = rope_cos_sin(positions, head_dim, rope_theta)
    kv_out: KVCache = []
    for layer_idx in range(streams[live[0]].cfg.depth):
        layers = {i: streams[i].layers[layer_idx] for i in live}
        qs, ks, vs, gates = [], [], [], {}
        for i in live:
            normed, gates[i] = layers[i].input_layernorm(hs[i], conds[i])
            att = layers[i].self_attn
            q, k, v = att.qkv(normed.to(att.q_proj.weight.dtype))
            qs.append(q)
            ks.append(k)
            vs.append(v)
        q = apply_rope(torch.cat(qs, dim=2), cos, sin)  # (B, N, T, hd)
        k = apply_rope(torch.cat(ks, dim=2), cos, sin)  # (B, K, T, hd)
        v = torch.cat(vs, dim=2)
        if keep_kv:
            kv_out.append((k, v))
        if past is not None:
            pk, pv = past[layer_idx]
            k, v = torch.cat([pk.to(k.dtype), k], dim=2), torch.cat([pv.to(v.dtype), v], dim=2)
        out = attend(q, k, v, mask)
        for i, part in zip(live, out.split(lengths, dim=1), strict=True):
            layer = layers[i]
            h = gated_residual(hs[i], _lin(layer.self_attn.o_proj, part).to(hs[i].dtype), gates[i])
            normed, gate = layer.post_attention_layernorm(h, conds[i])
            hs[i] = gated_residual(h, layer.mlp(normed.to(layer.mlp.up_proj.weight.dtype)).to(h.dtype), gate)
    outs: list[Tensor | None] = [None] * len(xs)
    for i in live:
        outs[i] = streams[i].norm(hs[i], conds[i])[0]
    return outs, (kv_out if keep_kv else None)
