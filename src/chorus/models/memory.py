"""How much memory a training step of π0.5 takes, before a run dies finding out.

``plan_memory(config, MemorySettings(...))`` counts, for one micro-batch:

- the resident state: every parameter in fp32 (the trainer keeps fp32 master weights and autocasts),
  or frozen ones in bf16 (``frozen_dtype``), AdamW's two fp32 moments per trainable parameter, their
  fp32 gradients;
- bf16 copies of weights under autocast: a trainable weight's copy is cached for the whole step; a
  frozen one is cast afresh at each use and kept by autograd until that layer's backward;
- activations, layer by layer: every tensor autograd keeps for backward, counted from the ops each
  layer runs (norms in fp32, matmul outputs in the compute dtype, RoPE's fp32 products, SDPA's
  q/k/v/output, the per-projection input copies autocast makes), with the VLM's last-layer work that
  reaches no loss left out; with activation checkpointing, only each layer's input, plus one layer
  recomputed at a time in backward;
- the peak, found by walking backward layer by layer (activations freed as gradients appear, a
  transient of gradient buffers per layer), and the optimizer step (two temporaries of the largest
  trainable tensor).

``fit(...)`` picks the largest micro-batch that divides the effective batch and fits a budget.
``measure_peak(...)`` measures a step's peak allocation (CPU: the profiler's allocation events; CUDA:
the caching allocator's statistics), which ``tests/test_model_memory.py`` holds the plan to (15 %).

>>> from chorus.models.config import get_model_config
>>> p = plan_memory(get_model_config("pi05"), MemorySettings(batch=8, finetune="lora", checkpointing=True))
>>> p.params > 3e9 and p.trainable < 0.2 * p.params
True
"""

from __future__ import annotations

import dataclasses
import gc
import math
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import torch
from torch import nn

from chorus.errors import ChorusError
from chorus.models.config import GemmaConfig, Pi05Config
from chorus.models.lora import PROJECTIONS, LoraSettings

GB = 1024**3
#: Gradient buffers alive at once while one layer's backward runs, in units of the layer's largest
#: gradients (attention's q/k/v/output gradients, or three of its MLP's hidden gradients), fitted on
#: CPU across the tiny configurations (tests/test_model_memory.py).
BACKWARD_TRANSIENT = 0.5

Finetune = Literal["lora", "full"]
PrecisionName = Literal["bf16", "fp32"]


@dataclass(frozen=True)
class MemorySettings:
    """One micro-batch of training, as ``chorus train`` runs it."""

    batch: int = 1  # tuples in the micro-batch
    finetune: Finetune = "lora"
    precision: PrecisionName = "bf16"  # bf16: autocast over fp32 master weights (the trainer on GPUs)
    checkpointing: bool = False  # activation checkpointing per transformer layer
    cameras: int = 2  # camera images per tuple (image slots filled)
    prompt_tokens: int | None = None  # prompt length (identity + task + state); None: the model's max_token_len
    noise_draws: int = 1  # flow-matching draws per encoded prefix (>1: the cached-prefix path)
    lora: LoraSettings = field(default_factory=LoraSettings)
    frozen_dtype: PrecisionName = "fp32"  # what frozen weights are stored in (LoRA)


@dataclass(frozen=True)
class Segment:
    """One layer (or group of small ops) in forward order."""

    name: str
    kept: float  # bytes autograd keeps for backward (without checkpointing)
    boundary: float  # bytes kept when checkpointed: the layer's inputs
    grads: float  # fp32 gradients of this segment's trainable parameters
    checkpointed: bool = False  # whether checkpointing applies (transformer layers)
    #: gradient buffers its backward leaves for an earlier segment to consume (the cached prefix's keys
    #: and values, one copy per noise draw, summed only when the prefix's own backward runs)
    carried: float = 0.0
    transient: float = 0.0  # the largest gradient buffers its backward holds at once
    freed_after: float = 0.0  # work its forward computes that reaches no loss, freed once the pass ends


@dataclass(frozen=True)
class MemoryPlan:
    settings: MemorySettings
    params: int
    trainable: int
    weights: float  # bytes of parameters as stored
    grads: float
    optimizer: float  # AdamW moments
    weight_cache: float  # bf16 copies of trainable weights under autocast (the whole step)
    segments: tuple[Segment, ...]
    shared: float  # masks, RoPE tables: kept once per pass
    peak_backward: float  # above the resident weights and optimizer state
    peak_step: float  # the optimizer step's temporaries above resident + grads

    @property
    def resident(self) -> float:
        return self.weights + self.optimizer

    @property
    def activations(self) -> float:
        """What forward keeps for backward, in all."""
        ck = self.settings.checkpointing
        return self.shared + sum(s.boundary if (ck and s.checkpointed) else s.kept for s in self.segments)

    @property
    def peak(self) -> float:
        """The step's peak allocation, resident state included."""
        return self.resident + max(self.peak_backward, self.grads + self.peak_step)


# --------------------------------------------------------------------------------------------- parameters
@dataclass(frozen=True)
class _Param:
    name: str
    numel: int
    segment: str
    matmul: bool  # a Linear/Conv weight or bias that autocast casts to the compute dtype
    trainable: bool


def _segment_of(name: str) -> str:
    if name.startswith("vision.encoder.layers."):
        return f"vision.{name.split('.')[3]}"
    if name.startswith("vision."):
        return "vision.embed"
    if name.startswith(("vlm.layers.", "expert.layers.")):
        stream, _, idx = name.split(".")[:3]
        return f"{stream}.{idx}"
    if name.startswith(("vlm.embed_tokens", "vision_proj")):
        return "prefix"
    return "heads"


_LORA_TARGET = re.compile(r"^(vlm|expert)\.layers\.\d+\.(self_attn\.(q|k|v|o)_proj|mlp\.(gate|up|down)_proj)$")


def _parameters(cfg: Pi05Config, finetune: Finetune, lora: LoraSettings) -> list[_Param]:
    """Every parameter of the model (built on the meta device: nothing is allocated), and under LoRA the
    adapters' A and B matrices, with whether each trains."""
    from chorus.models.pi05.model import Pi05Model

    with torch.device("meta"):
        model = Pi05Model(cfg)
    out: list[_Param] = []
    for mod_name, mod in model.named_modules():
        for p_name, p in mod.named_parameters(recurse=False):
            name = f"{mod_name}.{p_name}"
            trains = finetune == "full" or (
                (lora.train_vision and name.startswith("vision."))
                or (lora.train_projections and name.split(".", maxsplit=1)[0] in PROJECTIONS)
            )
            out.append(_Param(name, p.numel(), _segment_of(name), isinstance(mod, (nn.Linear, nn.Conv2d)), trains))
            if finetune == "lora" and trains:  # PEFT trains a copy of a modules_to_save module, keeps the original
                out.append(_Param(f"{name}.original", p.numel(), "frozen originals", False, False))
            if finetune == "lora" and p_name == "weight" and _LORA_TARGET.match(mod_name):
                r = lora.expert_rank if mod_name.startswith("expert") else lora.vlm_rank
                n_out, n_in = p.shape
                out.append(_Param(f"{mod_name}.lora", r * (n_in + n_out), _segment_of(name), True, True))
    return out


# -------------------------------------------------------------------------------------------- activations
@dataclass(frozen=True)
class _Dtypes:
    c: int  # bytes of a matmul output (the compute dtype)
    autocast: bool  # bf16 copies of fp32 inputs and weights at every matmul

    def inputs(self, uses: int) -> int:
        """Bytes per element kept for the input of ``uses`` matmuls fed the same fp32 tensor."""
        return 2 * uses if self.autocast else 4


def _gemma_stream(
    d: _Dtypes, tokens: int, g: GemmaConfig, *, adaptive: bool, rank: int, trained_norms: bool, post_attention: bool
) -> float:
    """Per sample: what one stream's half of a joint layer keeps, attention itself excluded.

    A norm keeps its input and 1/rms, and its normalised x only when what scales it trains (its own
    weight, or an adaRMS scale computed from the trained time embedding). A projection keeps its input
    only when its weight trains (under LoRA: the adapter's A does, the frozen base does not); autocast
    gives each projection its own bf16 copy of an fp32 input."""
    t, w, f = tokens, g.width, g.mlp_dim
    normed = 4 if (adaptive or trained_norms) else 0
    kept = t * w * (4 + normed) + t * 4  # the layer input (the norm squares it), normalised x, 1/rms
    kept += t * w * d.inputs(3)  # q/k/v input as the three projections (or their adapters) keep it
    kept += d.c * t * rank * 3  # LoRA A outputs of q, k, v
    if not post_attention:
        return kept
    kept += d.c * t * rank  # o_proj's LoRA A output (its input is the attention output, counted there)
    kept += t * w * 4 * (1 if adaptive else 0)  # o_proj output times the gate
    kept += t * w * (4 + normed) + t * 4  # h (the second norm squares it), normalised h, 1/rms
    kept += t * w * d.inputs(2)  # gate/up input
    kept += d.c * t * rank * 3  # LoRA A outputs of gate, up, down
    kept += d.c * t * f * 4  # gate out (gelu's input), gelu out, up out, their product (down's input)
    kept += t * w * 4 * (1 if adaptive else 0)  # down output times the gate
    return kept


def _attention(d: _Dtypes, g: GemmaConfig, queries: int, keys: int, *, outputs: bool) -> float:
    """Per sample: the joint attention of a layer as SDPA keeps it: the roped queries, keys and values
    repeated to every query head, its output and log-sum-exp, and the head-merged copy o_proj takes.
    (RoPE multiplies by tables that need no gradient, so it keeps only those, once per pass.)"""
    if not outputs:
        return 0.0  # (the last VLM layer of the cached prefix: only its keys and values go on)
    n, hd = g.num_heads, g.head_dim
    return queries * n * hd * d.c + keys * n * hd * 2 * d.c + queries * n * hd * 2 * d.c + queries * n * 4


def _frozen_weight_copies(params: list[_Param], segment: str, d: _Dtypes, frozen_dtype: PrecisionName) -> float:
    """Bytes of bf16 copies of frozen weights a segment's matmuls keep (autocast casts them at each use)."""
    if not d.autocast or frozen_dtype == "bf16":
        return 0.0
    return 2.0 * sum(p.numel for p in params if p.segment == segment and p.matmul and not p.trainable)


def _segments(cfg: Pi05Config, s: MemorySettings, params: list[_Param], d: _Dtypes) -> tuple[list[Segment], float]:
    """-> the segments in forward order, and what the passes keep once (masks, RoPE tables)."""
    b, cams = s.batch, s.cameras
    v, vlm, ex = cfg.vision, cfg.vlm, cfg.expert
    lp = cams * v.num_tokens + (cfg.max_token_len if s.prompt_tokens is None else s.prompt_tokens)
    h = cfg.action_horizon
    rank_v = s.lora.vlm_rank if s.finetune == "lora" else 0
    rank_e = s.lora.expert_rank if s.finetune == "lora" else 0
    grads = {}
    for p in params:
        if p.trainable:
            grads[p.segment] = grads.get(p.segment, 0.0) + 4.0 * p.numel

    def seg(
        name: str,
        kept: float,
        boundary: float,
        checkpointed: bool,
        owners: tuple[str, ...] = (),
        transient: float | None = None,
    ) -> Segment:
        """A segment whose parameters are those of ``owners`` (default: its own name)."""
        owners = owners or (name,)
        kept += sum(_frozen_weight_copies(params, o, d, s.frozen_dtype) for o in owners)
        g = sum(grads.get(o, 0.0) for o in owners)
        return Segment(name, kept, boundary, g, checkpointed, transient=0.5 * kept if transient is None else transient)

    def layer_grads(rows: int, queries: int, keys: int, heads: int, hd: int, mlp: list[tuple[int, int]]) -> float:
        """A layer's largest gradient buffers: attention's (q, k and v per head, output; fp32 in SDPA's
        backward) or three of its MLP's hidden gradients (per stream, as each stream's backward runs)."""
        att = rows * (2 * queries + 2 * keys) * heads * hd * 4
        return BACKWARD_TRANSIENT * max(att, *(rows * 3 * t * f * d.c for t, f in mlp))

    out: list[Segment] = []
    # -- vision: every camera of every tuple in one pass (nothing is kept when the tower is frozen)
    rows, n, w, m = b * cams, v.num_tokens, v.width, v.mlp_dim
    vision_trains = s.finetune == "full" or s.lora.train_vision
    if vision_trains:
        images = rows * 3 * v.image_size**2 * (2 if d.autocast else 4)  # as the patch conv takes them
        post = rows * n * (w * 4 + 2 * 4) + rows * n * w * d.inputs(1)  # post-LN input, mean/rstd, its output
        out.append(seg("vision.embed", images + post, 0.0, False))
        for i in range(v.depth):
            kept = rows * n * (w * (4 + 4) + 2 * 4 * 2)  # two residuals (the LayerNorms keep them), mean/rstd
            kept += rows * n * w * (d.inputs(3) + d.inputs(1))  # LN outputs as q/k/v and fc1 take them
            kept += rows * n * w * 5 * d.c + rows * v.num_heads * n * 4  # q, k, v, SDPA out, merged; lse
            kept += rows * n * m * 2 * d.c  # fc1 out, gelu out
            tr = layer_grads(rows, n, n, v.num_heads, w // v.num_heads, [(n, m)])
            out.append(seg(f"vision.{i}", kept, rows * n * w * 4, True, transient=tr))
    else:
        out.append(seg("vision.embed", rows * n * w * d.inputs(1), 0.0, False))  # what the trained projector takes
    out.append(seg("prefix", b * lp * 8, 0.0, False))  # token ids (the embeddings are the layers' inputs)

    # -- the Gemma streams
    trained_norms = s.finetune == "full"
    vlm_stream = {"adaptive": False, "rank": rank_v, "trained_norms": trained_norms}
    ex_stream = {"adaptive": True, "rank": rank_e, "trained_norms": trained_norms}
    shared = 0.0
    heads_b = b
    # The VLM's last-layer work that reaches no loss (everything after attention in the joint pass; the
    # queries' side too in the cached prefix) and its final norm: computed, then freed when its pass ends.
    final_norm = lp * vlm.width * (4 + 4 + 4)
    tail = _gemma_stream(d, lp, vlm, post_attention=True, **vlm_stream)
    tail -= _gemma_stream(d, lp, vlm, post_attention=False, **vlm_stream)
    if s.noise_draws > 1:
        tail += _attention(d, vlm, lp, lp, outputs=True)
    dead = b * (tail + final_norm)
    if s.noise_draws <= 1:
        total = lp + h
        shared += b * total * total * d.c + b * total * cfg.vlm.head_dim * 2 * 4  # additive mask, cos and sin
        for i in range(vlm.depth):
            last = i == vlm.depth - 1
            kept = _gemma_stream(d, lp, vlm, post_attention=not last, **vlm_stream)
            kept += _gemma_stream(d, h, ex, post_attention=True, **ex_stream)
            kept += _attention(d, vlm, total, total, outputs=True)
            boundary = b * (lp * vlm.width + h * ex.width) * 4
            tr = layer_grads(b, total, total, vlm.num_heads, vlm.head_dim, [(lp, vlm.mlp_dim), (h, ex.mlp_dim)])
            owners = (f"vlm.{i}", f"expert.{i}")
            layer = seg(f"joint.{i}", b * kept, boundary, not last, owners=owners, transient=tr)  # last kept whole
            out.append(dataclasses.replace(layer, freed_after=dead if last else 0.0))
    else:
        k = s.noise_draws
        shared += b * lp * lp * d.c + b * lp * cfg.vlm.head_dim * 2 * 4  # the prefix pass's mask and RoPE
        for i in range(vlm.depth):
            last = i == vlm.depth - 1
            kept = _gemma_stream(d, lp, vlm, post_attention=not last, **vlm_stream)
            kept += _attention(d, vlm, lp, lp, outputs=not last)
            tr = layer_grads(b, lp, lp, vlm.num_heads, vlm.head_dim, [(lp, vlm.mlp_dim)])
            layer = seg(f"vlm.{i}", b * kept, b * lp * vlm.width * 4, True, transient=tr)
            out.append(dataclasses.replace(layer, freed_after=dead if last else 0.0))
        bk = b * k
        shared += bk * h * (lp + h) * d.c + bk * h * cfg.vlm.head_dim * 2 * 4  # the actions' mask and RoPE
        past = bk * lp * ex.num_kv_heads * ex.head_dim * 2 * d.c  # the prefix's keys/values, one copy per draw
        for i in range(ex.depth):
            kept = _gemma_stream(d, h, ex, post_attention=True, **ex_stream)
            kept += _attention(d, ex, h, lp + h, outputs=True)
            # checkpointed, a layer keeps its inputs: the actions' hidden states and the prefix's keys/values
            tr = layer_grads(bk, h, lp + h, ex.num_heads, ex.head_dim, [(h, ex.mlp_dim)])
            last = i == ex.depth - 1  # kept whole: its backward comes first
            layer = seg(f"expert.{i}", bk * kept, bk * h * ex.width * 4 + past, not last, transient=tr)
            out.append(dataclasses.replace(layer, carried=past))
        heads_b = bk
    # -- action in/out, the expert's final norm, the loss
    hb = heads_b
    heads = hb * h * cfg.action_dim * (4 + (2 if d.autocast else 0))  # x_t as action_in_proj takes it
    heads += hb * h * ex.width * (4 + 4 + d.inputs(1))  # final adaRMSNorm: input, normalised, output as projected
    heads += hb * h * cfg.action_dim * 4 * 4  # velocity, error terms of the loss
    out.append(seg("heads", heads, 0.0, False))
    return out, shared


# ---------------------------------------------------------------------------------------------- the plan
def plan_memory(cfg: Pi05Config, s: MemorySettings) -> MemoryPlan:
    """The memory of one training step of ``cfg`` as ``s`` describes it (see the module's docstring)."""
    if s.batch < 1 or s.cameras < 0 or s.noise_draws < 1:
        raise ChorusError("batch and noise draws must be at least 1, cameras at least 0")
    if s.finetune == "full" and s.frozen_dtype == "bf16":
        raise ChorusError("frozen_dtype bf16 applies to LoRA (a full finetune freezes nothing)")
    params = _parameters(cfg, s.finetune, s.lora)
    autocast = s.precision == "bf16"
    d = _Dtypes(c=2 if autocast else 4, autocast=autocast)
    n_all = sum(p.numel for p in params)
    trainable = [p for p in params if p.trainable]
    n_train = sum(p.numel for p in trainable)
    frozen_bytes = 2 if s.frozen_dtype == "bf16" else 4
    weights = sum(p.numel * (4 if p.trainable else frozen_bytes) for p in params)
    grads = 4.0 * n_train
    cache = 2.0 * sum(p.numel for p in trainable if p.matmul) if autocast else 0.0
    segments, shared = _segments(cfg, s, params, d)
    ck = s.checkpointing
    # Trainable weights' bf16 copies: autocast caches them for the step, except in checkpointed layers,
    # whose forward casts afresh (not kept) and whose recomputation casts again.
    copies = {sg.name: 2.0 * sum(p.numel for p in trainable if p.matmul and p.segment in _owners(sg.name))
              for sg in segments} if autocast else {}  # fmt: skip
    cache = sum(v for n, v in copies.items() if not (ck and _segment(segments, n).checkpointed))
    kept = [sg.boundary if (ck and sg.checkpointed) else sg.kept for sg in segments]

    # Forward: what is kept so far, plus a checkpointed layer's own work while it runs, plus work that
    # reaches no loss until its pass ends.
    alive, peak = shared + cache, 0.0
    for sg, k in zip(segments, kept, strict=True):
        if ck and sg.checkpointed:
            peak = max(peak, alive + sg.kept + copies.get(sg.name, 0.0))
        alive += k
        peak = max(peak, alive + sg.freed_after)
    # Backward, layer by layer from the last: what is still kept, gradients so far, this layer's buffers
    # (and, checkpointed, its recomputed work).
    grads_so_far = carried = 0.0
    for sg, k in zip(reversed(segments), reversed(kept), strict=True):
        if sg.name.startswith("vlm.") and carried:
            carried = 0.0  # the prefix's backward sums the draws' key/value gradients
        recomputed = sg.kept + copies.get(sg.name, 0.0) if (ck and sg.checkpointed) else 0.0
        now = alive + recomputed + grads_so_far + carried + sg.grads + sg.transient
        peak = max(peak, now)
        alive -= k
        grads_so_far += sg.grads
        carried += sg.carried
    largest = max((p.numel for p in trainable), default=0)
    return MemoryPlan(
        settings=s,
        params=n_all,
        trainable=n_train,
        weights=float(weights),
        grads=grads,
        optimizer=8.0 * n_train,
        weight_cache=cache,
        segments=tuple(segments),
        shared=shared,
        peak_backward=peak,
        peak_step=2.0 * 4 * largest,  # AdamW (one tensor at a time): sqrt of the second moment, the division
    )


def _owners(segment: str) -> tuple[str, ...]:
    """The parameter groups a segment runs (a joint layer runs the VLM's and the expert's layer)."""
    if segment.startswith("joint."):
        i = segment.split(".")[1]
        return (f"vlm.{i}", f"expert.{i}")
    return (segment,)


def _segment(segments: list[Segment], name: str) -> Segment:
    return next(sg for sg in segments if sg.name == name)


#: Of a card's memory, what a plan may fill: the rest is the CUDA context and the caching allocator's
#: fragmentation (reserved above allocated), a few percent of a card in practice.
DEFAULT_HEADROOM = 0.1


def fit(
    cfg: Pi05Config,
    s: MemorySettings,
    *,
    effective_batch: int,
    budget: float,
    world_size: int = 1,
    headroom: float = DEFAULT_HEADROOM,
) -> tuple[int, int, MemoryPlan] | None:
    """The largest micro-batch (tuples per process per forward) that divides ``effective_batch`` over
    ``world_size`` processes and whose plan's peak is within ``budget`` bytes less ``headroom`` of it
    -> (micro, accumulation, plan), or None when not even one tuple fits."""
    if effective_batch < 1 or world_size < 1 or effective_batch % world_size:
        raise ChorusError(f"batch {effective_batch} does not split over {world_size} process(es)")
    if not 0.0 <= headroom < 1.0:
        raise ChorusError(f"headroom is a fraction of the budget in [0, 1), got {headroom}")
    per_process = effective_batch // world_size
    usable = budget * (1.0 - headroom)
    for micro in sorted((m for m in range(1, per_process + 1) if per_process % m == 0), reverse=True):
        plan = plan_memory(cfg, dataclasses.replace(s, batch=micro))
        if plan.peak <= usable:
            return micro, per_process // micro, plan
    return None


def layer_table(plan: MemoryPlan) -> list[tuple[str, int, float, float]]:
    """Segments, consecutive alike ones grouped -> (label such as 'joint 0..16', count, bytes kept
    each without checkpointing, bytes kept each as planned)."""
    groups: list[tuple[str, list[int], float, float]] = []  # kind, layer numbers, kept, kept as planned
    for sg in plan.segments:
        kind, _, idx = sg.name.rpartition(".")
        if not idx.isdigit():
            kind, idx = sg.name, ""
        planned = sg.boundary if (plan.settings.checkpointing and sg.checkpointed) else sg.kept
        if groups and groups[-1][0] == kind and idx and math.isclose(groups[-1][2], sg.kept):
            groups[-1][1].append(int(idx))
        else:
            groups.append((kind, [int(idx)] if idx else [], sg.kept, planned))
    out = []
    for kind, idx, kept, planned in groups:
        label = kind if not idx else f"{kind} {idx[0]}" + (f"..{idx[-1]}" if len(idx) > 1 else "")
        out.append((label, max(1, len(idx)), kept, planned))
    return out


def parse_bytes(text: str) -> float:
    """'24GB', '24 GiB', '80g', '1.5TB' -> bytes (GB means GiB here, as GPU vendors' cards are sized)."""
    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*([kKmMgGtT]?)(i?[bB])?\s*", text)
    if m is None or not math.isfinite(float(m.group(1))):
        raise ChorusError(f"not an amount of memory: {text!r} (e.g. 24GB)")
    scale = {"": 1, "k": 1024, "m": 1024**2, "g": GB, "t": 1024**4}[m.group(2).lower()]
    return float(m.group(1)) * scale


# ------------------------------------------------------------------------------------------- measurement
def measure_peak(step: Callable[[], None], device: torch.device | str = "cpu") -> float:
    """Peak bytes allocated while ``step()`` runs, above what was allocated when it started.

    CUDA: the caching allocator's peak statistic. CPU: the running sum of the profiler's allocation
    and free events (each allocation's size as the allocator saw it)."""
    device = torch.device(device)
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        base = torch.cuda.memory_allocated(device)
        torch.cuda.reset_peak_memory_stats(device)
        step()
        torch.cuda.synchronize(device)
        return float(torch.cuda.max_memory_allocated(device) - base)
    from torch.profiler import ProfilerActivity, profile

    # Garbage from before (reference cycles) must not be collected mid-step: its frees would count here.
    gc.collect()
    gc.disable()
    try:
        with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
            step()
    finally:
        gc.enable()
    events = sorted((e.start_ns(), e.nbytes()) for e in prof.profiler.kineto_results.events() if e.name() == "[memory]")
    run = peak = 0
    for _, nbytes in events:
        run += nbytes
        peak = max(peak, run)
    return float(peak)
