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
import torch.utils.checkpoint
from torch import Tensor, nn

from chorus.models.pi05.gemma import GemmaLayer, GemmaStream, apply_rope, gated_residual, rope_cos_sin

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


def attend(q: Tensor, k: Tensor, v: Tensor, mask: Tensor, masks: dict[torch.dtype, Tensor] | None = None) -> Tensor:
    """q (B, N, Tq, hd), k/v (B, K, Tk, hd), mask (B, Tq, Tk) bool -> (B, Tq, N·hd).

    The additive mask is made in the queries' dtype: float32's minimum would round to -inf in bf16.
    ``masks`` keeps it per dtype across calls, so every layer of a forward pass shares one copy.
    """
    rep = q.shape[1] // k.shape[1]
    if rep > 1:
        k, v = k.repeat_interleave(rep, dim=1), v.repeat_interleave(rep, dim=1)
    add = None if masks is None else masks.get(q.dtype)
    if add is None:
        add = additive_mask(mask, q.dtype)
        if masks is not None:
            masks[q.dtype] = add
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
    checkpoint: bool = False,
    checkpoint_last: bool = True,
    preserve_rng: bool = True,
) -> tuple[list[Tensor | None], KVCache | None]:
    """Run the decoder layers over any subset of streams in one sequence.

    xs: per stream (B, T_i, D_i) or None (stream absent). The present streams' tokens are concatenated in
    order; ``positions`` (B, ΣT_i) and ``mask`` (B, ΣT_i, T_past + ΣT_i) bool cover them. ``past``: cached
    keys/values of earlier tokens (the prefix) that every query may attend to subject to ``mask``.
    Returns each present stream's final-normed output and, with ``keep_kv``, this call's own keys/values.
    ``checkpoint``: activation checkpointing with the joint layer as the unit; only each layer's inputs
    are kept for backward, and the layer is run again when its gradients are needed. ``checkpoint_last``
    False keeps the last layer whole: when the loss follows it directly, its backward runs first, so a
    recomputation would hold the same memory at once and cost a layer's forward for nothing.
    ``preserve_rng``: replay the random state when recomputing (needed only with dropout active).
    """
    live = [i for i, x in enumerate(xs) if x is not None]
    hs = [xs[i] for i in live]
    lengths = [h.shape[1] for h in hs]
    head_dim = streams[live[0]].cfg.head_dim
    cos, sin = rope_cos_sin(positions, head_dim, rope_theta)
    masks: dict[torch.dtype, Tensor] = {}  # the additive mask, made once by the first layer that needs it
    kv_out: KVCache = []
    depth = streams[live[0]].cfg.depth
    for layer_idx in range(depth):
        layers = [streams[i].layers[layer_idx] for i in live]
        cs = [conds[i] for i in live]
        pkv = None if past is None else past[layer_idx]
        if checkpoint and torch.is_grad_enabled() and (checkpoint_last or layer_idx < depth - 1):
            hs, kv = torch.utils.checkpoint.checkpoint(
                joint_layer, layers, hs, cs, cos, sin, mask, pkv, lengths, masks, use_reentrant=False,
                preserve_rng_state=preserve_rng,
            )  # fmt: skip
        else:
            hs, kv = joint_layer(layers, hs, cs, cos, sin, mask, pkv, lengths, masks)
        if keep_kv:
            kv_out.append(kv)
    outs: list[Tensor | None] = [None] * len(xs)
    for i, h in zip(live, hs, strict=True):
        outs[i] = streams[i].norm(h, conds[i])[0]
    return outs, (kv_out if keep_kv else None)


def joint_layer(
    layers: Sequence[GemmaLayer],
    hs: Sequence[Tensor],
    conds: Sequence[Tensor | None],
    cos: Tensor,
    sin: Tensor,
    mask: Tensor,
    past: tuple[Tensor, Tensor] | None,
    lengths: Sequence[int],
    masks: dict[torch.dtype, Tensor] | None = None,
) -> tuple[list[Tensor], tuple[Tensor, Tensor]]:
    """One decoder layer of every present stream with their attention joined: each stream's tokens
    (B, T_i, D_i) -> the same shapes, and this layer's keys/values (B, K, ΣT_i, hd) after RoPE."""
    qs, ks, vs, gates = [], [], [], []
    for layer, h, cond in zip(layers, hs, conds, strict=True):
        normed, gate = layer.input_layernorm(h, cond)
        att = layer.self_attn
        q, k, v = att.qkv(normed.to(att.q_proj.weight.dtype))
        qs.append(q)
        ks.append(k)
        vs.append(v)
        gates.append(gate)
    q = apply_rope(torch.cat(qs, dim=2), cos, sin)  # (B, N, T, hd)
    k = apply_rope(torch.cat(ks, dim=2), cos, sin)  # (B, K, T, hd)
    v = torch.cat(vs, dim=2)
    kv = (k, v)
    if past is not None:
        pk, pv = past
        k, v = torch.cat([pk.to(k.dtype), k], dim=2), torch.cat([pv.to(v.dtype), v], dim=2)
    out = attend(q, k, v, mask, masks)
    new = []
    for layer, x, cond, gate, part in zip(layers, hs, conds, gates, out.split(lengths, dim=1), strict=True):
        h = gated_residual(x, _lin(layer.self_attn.o_proj, part).to(x.dtype), gate)
        normed, gate2 = layer.post_attention_layernorm(h, cond)
        new.append(gated_residual(h, layer.mlp(normed.to(layer.mlp.up_proj.weight.dtype)).to(h.dtype), gate2))
    return new, kv
