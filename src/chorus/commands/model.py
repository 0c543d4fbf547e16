"""`chorus model configs | inspect | random | repatch | restem`: what a configuration or a checkpoint holds."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import tyro

from chorus.console import console, table
from chorus.errors import require_new_dir
from chorus.models.memory import DEFAULT_HEADROOM, MemorySettings


def _fmt(n: int) -> str:
    for unit, div in (("B", 1e9), ("M", 1e6), ("k", 1e3)):
        if n >= div:
            return f"{n / div:.2f}{unit}"
    return str(n)


@dataclass(frozen=True)
class ModelConfigs:
    """List the named model configurations with their sizes (parameters counted without allocating them)."""

    def run(self) -> None:
        from chorus.models.config import get_model_config, list_model_configs
        from chorus.models.flops import count_parameters, query_cost

        t = table("model configs", "name", "vlm", "expert", "vision", "image px", "tokens/img", "params", "GFLOP/query")
        for name in list_model_configs():
            c = get_model_config(name)
            q = query_cost(c, cameras=2)
            t.add_row(
                name,
                f"{c.names.get('vlm', '?')} ({c.vlm.width}x{c.vlm.depth})",
                f"{c.names.get('expert', '?')} ({c.expert.width}x{c.expert.depth})",
                c.names.get("vision", "?"),
                str(c.vision.image_size),
                str(c.vision.num_tokens),
                _fmt(count_parameters(c)["total"]),
                f"{q.total / 1e9:,.1f}",
            )
        console.print(t)
        console.print("GFLOP/query: two cameras, a full prompt, 10 denoising steps (benchmarks/model.py)")


@dataclass(frozen=True)
class ModelInspect:
    """Load a checkpoint directory (CHORUS, openpi or LeRobot layout) and report what is in it."""

    path: tyro.conf.Positional[Path]  # directory with model.safetensors (+ config.json)

    def run(self) -> None:
        from chorus.models.weights import load_pretrained, parameter_counts, to_layout

        model, report = load_pretrained(self.path, strict=False)
        c = report.config
        console.print(f"layout: {report.layout}")
        info = table("configuration", "part", "value")
        for part, g in (("vlm", c.vlm), ("expert", c.expert)):
            name = c.names.get(part)
            info.add_row(
                part,
                (f"{name}: " if name else "")
                + f"width {g.width}, depth {g.depth}, mlp {g.mlp_dim}, heads {g.num_heads}/{g.num_kv_heads} kv, "
                f"head_dim {g.head_dim}",
            )
        v = c.vision
        info.add_row(
            "vision",
            f"{v.image_size} px / patch {v.patch_size} ({v.num_tokens} tokens), width {v.width}, depth {v.depth}, "
            f"mlp {v.mlp_dim}, heads {v.num_heads}",
        )
        info.add_row("actions", f"dim {c.action_dim}, horizon {c.action_horizon}")
        info.add_row("prompt", f"{c.max_token_len} tokens, tokenizer {c.tokenizer}, vocab {c.vocab_size}")
        console.print(info)
        counts = table("parameters", "module", "count")
        for k, n in parameter_counts(model).items():
            counts.add_row(k, f"{n:,}")
        console.print(counts)
        for note in report.notes:
            console.print(f"note: {note}")
        if report.ignored:
            console.print(f"ignored (known, unused): {', '.join(report.ignored)}")
        missing = [to_layout(k, report.layout) for k in report.missing]  # named as the file names them
        for label, keys in (("missing", missing), ("unexpected", report.unexpected)):
            if keys:
                shown = ", ".join(keys[:8]) + (f" … (+{len(keys) - 8})" if len(keys) > 8 else "")
                console.print(f"{label} {len(keys)}: {shown}")
        console.print("ok: every tensor fits" if report.ok else "warning: the checkpoint does not fully fit")


@dataclass(frozen=True)
class ModelRandom:
    """Write a randomly initialised checkpoint of a named config in a real layout (to test a pipeline)."""

    out: tyro.conf.Positional[Path]  # new directory
    config: str = "pi05_tiny"  # a name from `chorus model configs`
    layout: Literal["chorus", "openpi", "lerobot"] = "chorus"
    seed: int = 0

    def run(self) -> None:
        import torch

        from chorus.models.config import get_model_config
        from chorus.models.pi05 import Pi05Model
        from chorus.models.weights import save_pretrained

        require_new_dir(self.out)
        torch.manual_seed(self.seed)
        save_pretrained(Pi05Model(get_model_config(self.config)), self.out, layout=self.layout)
        console.print(f"ok: random {self.config} checkpoint ({self.layout} layout) written to {self.out}")


@dataclass(frozen=True)
class ModelRepatch:
    """Re-patch a trained backbone's vision tower to coarser patches (fewer image tokens per camera):
    the patch kernel is tiled, position embeddings pooled, every other weight kept. Train it further
    (``chorus train ... --init OUT``) before use."""

    src: tyro.conf.Positional[Path]  # a checkpoint (`chorus train` run step or export) or a weights directory
    out: tyro.conf.Positional[Path]  # new directory (model.safetensors + config.json, CHORUS layout)
    patch_size: int = 16  # a multiple of the current patch size that divides the image side

    def run(self) -> None:
        from chorus.checkpoint import load_weights
        from chorus.models.surgery import repatch_vision
        from chorus.models.weights import save_pretrained

        require_new_dir(self.out)
        model, _ = load_weights(self.src)
        before = model.config.vision
        new = repatch_vision(model, self.patch_size)
        save_pretrained(new, self.out)
        console.print(
            f"ok: vision patches {before.patch_size} -> {self.patch_size} px "
            f"({before.num_tokens} -> {new.config.vision.num_tokens} tokens per camera) written to {self.out}"
        )


@dataclass(frozen=True)
class ModelRestem:
    """Put a convolutional stem in front of a trained backbone's vision tower (3x3 stride-2 convolutions,
    then a smaller patch conv; the same tokens per camera). The stem and the patch conv start fresh,
    every other weight is kept. Train it further (``chorus train ... --init OUT``) before use."""

    src: tyro.conf.Positional[Path]  # a checkpoint (`chorus train` run step or export) or a weights directory
    out: tyro.conf.Positional[Path]  # new directory (model.safetensors + config.json, CHORUS layout)
    stem: tuple[int, ...] = (24, 48, 96)  # output channels of each stride-2 convolution

    def run(self) -> None:
        from chorus.checkpoint import load_weights
        from chorus.models.surgery import restem_vision
        from chorus.models.weights import save_pretrained

        require_new_dir(self.out)
        model, _ = load_weights(self.src)
        new = restem_vision(model, self.stem)
        save_pretrained(new, self.out)
        v = new.config.vision
        console.print(
            f"ok: vision stem {v.stem} then a {v.patch_kernel} px patch conv ({v.num_tokens} tokens per camera) "
            f"written to {self.out}"
        )


@dataclass(frozen=True)
class ModelMemory:
    """How much memory one training step takes: parameters, gradients, optimizer state, activations per
    layer, the peak, and the micro-batch x accumulation that fits a card (`--budget 24GB`)."""

    config: tyro.conf.Positional[str]  # a name from `chorus model configs`
    settings: Annotated[MemorySettings, tyro.conf.OmitArgPrefixes]  # --batch is the effective batch here
    budget: str | None = None  # memory of one card, e.g. 24GB: which micro-batch x accumulation fits
    world_size: int = 1  # processes (cards) sharing the effective batch
    headroom: float = DEFAULT_HEADROOM  # fraction of the budget left for the CUDA context and fragmentation

    def run(self) -> None:
        import dataclasses

        from chorus.models.config import get_model_config
        from chorus.models.memory import GB, fit, layer_table, parse_bytes, plan_memory

        cfg = get_model_config(self.config)
        s = self.settings
        budget = None if self.budget is None else parse_bytes(self.budget)
        fitted = None
        if budget is not None:
            fitted = fit(cfg, s, effective_batch=s.batch, budget=budget, world_size=self.world_size,
                         headroom=self.headroom)  # fmt: skip
        micro = fitted[0] if fitted else s.batch // max(1, self.world_size) or 1
        plan = fitted[2] if fitted else plan_memory(cfg, dataclasses.replace(s, batch=micro))

        def gb(x: float) -> str:
            return f"{x / GB:,.2f} GB"

        mode = (f"{s.finetune}, {s.precision}{' autocast' if s.precision == 'bf16' else ''}, "
                f"{'activation checkpointing' if s.checkpointing else 'no checkpointing'}, {s.cameras} camera(s), "
                f"prompt {s.prompt_tokens or cfg.max_token_len} tokens, {s.noise_draws} noise draw(s)")  # fmt: skip
        t = table(f"{self.config}: one training step of {micro} tuple(s) per process ({mode})", "", "size")
        t.add_row("parameters", f"{plan.params:,} ({plan.trainable:,} trained)")
        t.add_row("weights", gb(plan.weights) + (" (frozen ones in bf16)" if s.frozen_dtype == "bf16" else ""))
        t.add_row("gradients (fp32)", gb(plan.grads))
        t.add_row("optimizer state (AdamW, fp32)", gb(plan.optimizer))
        if plan.weight_cache:
            t.add_row("bf16 copies of trained weights", gb(plan.weight_cache))
        t.add_row("activations (kept for backward)", gb(plan.activations))
        t.add_row("optimizer step temporaries", gb(plan.peak_step))
        t.add_row("peak", gb(plan.peak))
        console.print(t)
        layers = table("activations per layer and micro-batch", "layer", "count", "kept each", "as planned each")
        for name, count, kept, planned in layer_table(plan):
            layers.add_row(name, str(count), gb(kept), gb(planned))
        layers.add_row("masks, RoPE tables", "1", gb(plan.shared), gb(plan.shared))
        console.print(layers)
        if budget is None:
            return
        if fitted is None:
            console.print(
                f"does not fit {self.budget} (less {self.headroom:.0%} headroom) even at one tuple per forward: "
                f"peak {gb(plan.peak)}; try --finetune lora, --checkpointing or --frozen-dtype bf16"
            )
            return
        micro, accum, plan = fitted
        console.print(
            f"fits {self.budget} (using {gb(budget * (1 - self.headroom))}): micro-batch {micro} x {accum} "
            f"accumulation step(s) x {self.world_size} process(es) = batch {s.batch}; peak {gb(plan.peak)}"
        )


ModelCommand = (
    Annotated[ModelConfigs, tyro.conf.subcommand("configs")]
    | Annotated[ModelMemory, tyro.conf.subcommand("memory")]
    | Annotated[ModelInspect, tyro.conf.subcommand("inspect")]
    | Annotated[ModelRandom, tyro.conf.subcommand("random")]
    | Annotated[ModelRepatch, tyro.conf.subcommand("repatch")]
    | Annotated[ModelRestem, tyro.conf.subcommand("restem")]
)


@dataclass(frozen=True)
class Model:
    """The π0.5 backbone: configs, memory, inspect, random, repatch, restem."""

    cmd: ModelCommand

    def run(self) -> None:
        self.cmd.run()
