"""Full-size π0.5 with random weights, as `chorus train` runs it: training steps measured against the
memory plan, with and without activation checkpointing, and batched bf16 sampling latency.

    python benchmarks/gpu_pi05.py                                         # pi05 on cuda (one H100-class GPU)
    python benchmarks/gpu_pi05.py --config pi05_tiny --device cpu --micro-batches 32   # small, on a CPU

For LoRA (the paper's ranks; vision tower and projections trained in full) and full finetuning, with
checkpointing off and on, at each micro-batch: a training step as the trainer takes it (fp32 master
weights, bf16 autocast on a GPU, AdamW, backward inside autocast) -> median step time (the two
settings' steps interleaved), tokens/s, and the step's peak allocation above the resident state,
beside the plan's (`chorus.models.memory`; on CUDA the allocator's peak statistic, on a CPU the
profiler's allocation events). A step that runs out
of memory is recorded as such with the plan's peak beside it. Then sampling latency (10 steps, KV
cache, the merged model in bf16 on a GPU) for 1, 2, 4 and 8 robots batched. Stops starting new
measurements past ``--max-seconds``. Prints a table and writes JSON.
"""

from __future__ import annotations

import contextlib
import gc
import platform
import statistics
import time
from dataclasses import dataclass
from pathlib import Path

import torch
import tyro
from rich.console import Console
from rich.table import Table

from chorus.models import ModelBatch, Observation, Pi05Model, get_model_config
from chorus.models.lora import LoraSettings, apply_lora
from chorus.models.memory import GB, MemorySettings, measure_peak, plan_memory
from chorus.models.pi05 import set_precision
from common import args_dict, median_ms, save


@dataclass(frozen=True)
class Args:
    config: str = "pi05"
    device: str = "cuda"
    cameras: int = 2
    prompt_tokens: int = 64  # real identity prompts with a ~11-D state are 35–60 tokens
    micro_batches: tuple[int, ...] = (8, 16, 32)
    finetunes: tuple[str, ...] = ("lora", "full")
    sample_batches: tuple[int, ...] = (1, 2, 4, 8)
    repeats: int = 5  # timed steps per setting (interleaved) and sampling calls
    max_seconds: float = 420.0  # no new measurement starts after this (the whole run stays under 8 min)
    out: Path = Path("benchmarks/results/gpu_pi05.json")


def batch_of(cfg, b: int, args: Args) -> ModelBatch:
    cfg = cfg.replace(max_token_len=args.prompt_tokens)
    obs = Observation.fake(cfg, batch_size=b, slots=tuple(f"cam{i}" for i in range(args.cameras)))
    h = cfg.action_horizon
    dims = torch.arange(32).expand(b, -1) < 11
    return ModelBatch(obs, torch.randn(b, h, 32), dims, torch.zeros(b, h, dtype=torch.bool)).to(args.device)


def autocast(cuda: bool):
    return torch.autocast("cuda", dtype=torch.bfloat16) if cuda else contextlib.nullcontext()


def train_rows(args: Args, cfg, finetune: str, started: float) -> list[dict]:
    """Per micro-batch: each setting's step peak (against the plan), then step times with checkpointing
    off and on interleaved step by step, so that drift on a shared machine falls on both alike."""
    cuda = args.device.startswith("cuda")
    torch.manual_seed(0)
    model = Pi05Model(cfg).to(args.device)
    base = model
    if finetune == "lora":
        model = apply_lora(model, LoraSettings())
    trainable = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(trainable, lr=2.5e-5, betas=(0.9, 0.95), weight_decay=1e-10, foreach=False)
    rows = []
    for b in args.micro_batches:
        batch = batch_of(cfg, b, args)

        def step(batch: ModelBatch = batch, model: torch.nn.Module = model, opt=opt) -> None:
            opt.zero_grad(set_to_none=True)
            with autocast(cuda):
                loss = model(batch).float().mean()
                loss.backward()
            opt.step()
            if cuda:
                torch.cuda.synchronize()

        group = {}
        for checkpointing in (False, True):
            base.activation_checkpointing = checkpointing
            settings = MemorySettings(batch=b, finetune=finetune, precision="bf16" if cuda else "fp32",
                                      checkpointing=checkpointing, cameras=args.cameras,
                                      prompt_tokens=args.prompt_tokens)  # fmt: skip
            plan = plan_memory(cfg, settings)
            planned = plan.peak - plan.resident  # above the weights and the optimizer state
            row = {"what": f"{finetune} step, micro {b}{', checkpointed' if checkpointing else ''}",
                   "finetune": finetune, "micro_batch": b, "checkpointing": checkpointing,
                   "plan_peak_gib": plan.peak / GB, "plan_step_gib": planned / GB}  # fmt: skip
            rows.append(row)
            if time.perf_counter() - started > args.max_seconds:
                row["skipped"] = "time"
                continue
            try:
                step()  # warm-up; the optimizer's state exists from here on, as in a run
                opt.zero_grad(set_to_none=True)
                measured = measure_peak(step, args.device)
                row |= {"measured_step_gib": measured / GB, "measured_over_plan": measured / planned}
                if cuda:
                    row["peak_allocated_gib"] = torch.cuda.max_memory_allocated() / GB
                group[checkpointing] = (row, [])
            except torch.OutOfMemoryError:
                row["ms"] = "OOM"
                opt.zero_grad(set_to_none=True)
                gc.collect()
                torch.cuda.empty_cache()
        for _ in range(args.repeats):
            for checkpointing, (_, times) in group.items():
                base.activation_checkpointing = checkpointing
                t = time.perf_counter()
                step()
                times.append((time.perf_counter() - t) * 1e3)
        tokens = b * (args.cameras * cfg.vision.num_tokens + args.prompt_tokens + cfg.action_horizon)
        for row, times in group.values():
            ms = statistics.median(times)
            row |= {"ms": ms, "tokens_per_s": tokens / (ms / 1e3)}
        if True in group and False in group:
            group[True][0]["cost_vs_plain"] = group[True][0]["ms"] / group[False][0]["ms"]
        del batch, step
    del model, base, opt, trainable
    gc.collect()
    if cuda:
        torch.cuda.empty_cache()
    return rows


def sample_rows(args: Args, cfg, started: float) -> list[dict]:
    cuda = args.device.startswith("cuda")
    sync = torch.cuda.synchronize if cuda else None
    torch.manual_seed(0)
    model = Pi05Model(cfg).to(args.device).eval()
    if cuda:
        model = set_precision(model, "bfloat16")
    rows = []
    for b in args.sample_batches:
        if time.perf_counter() - started > args.max_seconds:
            rows.append({"what": f"sample, {b} robots batched", "skipped": "time"})
            continue
        obs = batch_of(cfg, b, args).obs

        def query(obs: Observation = obs) -> None:
            with autocast(cuda):
                model.sample_actions(obs)

        rows.append({"what": f"sample, {b} robots batched", "robots": b, "ms": median_ms(query, args.repeats, sync)})
    return rows


def main(args: Args) -> dict:
    console = Console()
    started = time.perf_counter()
    cfg = get_model_config(args.config)
    cuda = args.device.startswith("cuda")
    rows = []
    for finetune in args.finetunes:
        rows += train_rows(args, cfg, finetune, started)
    rows += sample_rows(args, cfg, started)
    device = torch.cuda.get_device_name() if cuda else platform.processor() or "cpu"
    result = {
        "benchmark": "gpu_pi05",
        "device": device,
        "torch": torch.__version__,
        "args": args_dict(args),
        "seconds": time.perf_counter() - started,
        "rows": rows,
    }
    table = Table(title=f"{args.config} on {device}: {args.cameras} cameras, {args.prompt_tokens}-token prompt")
    for col in ("measurement", "ms", "tokens/s", "x plain", "GiB", "plan GiB", "/plan"):
        table.add_column(col)

    def f(x, fmt: str) -> str:
        return format(x, fmt) if isinstance(x, float) else ("-" if x is None else str(x))

    for r in rows:
        table.add_row(r["what"], f(r.get("ms", r.get("skipped")), ".1f"), f(r.get("tokens_per_s"), ",.0f"),
                      f(r.get("cost_vs_plain"), ".2f"), f(r.get("measured_step_gib"), ".3f"),
                      f(r.get("plan_step_gib"), ".3f"), f(r.get("measured_over_plan"), ".2f"))  # fmt: skip
    console.print(table)
    console.print(
        f"{result['seconds']:.0f} s. GiB: a step's peak above the weights and optimizer state, measured and planned; "
        "x plain: a checkpointed step's time over the plain one's; sampling: 10 steps with the KV cache"
    )
    return save(result, args.out, console)


if __name__ == "__main__":
    main(tyro.cli(Args))
