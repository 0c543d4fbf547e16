"""Full-size π0.5 on a GPU with random weights: bf16 forward/backward, LoRA memory, batched sampling latency.

    python benchmarks/gpu_pi05.py                                  # pi05 on cuda (one H100-class GPU)
    python benchmarks/gpu_pi05.py --config pi05_tiny --device cpu  # the same script, small, on a CPU

Measures, in one run: a LoRA training step (paper ranks, vision + projections trained in full, bf16
weights for the frozen base) at a few batch sizes with peak memory; sampling latency (10 steps, KV
cache) for 1, 2, 4 and 8 robots' queries batched together. Prints a table and writes JSON.
"""

from __future__ import annotations

import platform
import time
from dataclasses import dataclass
from pathlib import Path

import torch
import tyro
from rich.console import Console
from rich.table import Table

from chorus.models import ModelBatch, Observation, Pi05Model, get_model_config
from chorus.models.lora import LoraSettings, apply_lora, trainable_counts
from chorus.models.pi05 import set_precision
from common import args_dict, median_ms, save


@dataclass(frozen=True)
class Args:
    config: str = "pi05"
    device: str = "cuda"
    cameras: int = 2
    prompt_tokens: int = 64  # real identity prompts with a ~11-D state are 35–60 tokens
    train_batches: tuple[int, ...] = (8, 32)
    sample_batches: tuple[int, ...] = (1, 2, 4, 8)
    repeats: int = 5
    out: Path = Path("benchmarks/results/gpu_pi05.json")


def batch_of(cfg, b: int, args: Args) -> ModelBatch:
    cfg = cfg.replace(max_token_len=args.prompt_tokens)
    obs = Observation.fake(cfg, batch_size=b, slots=tuple(f"cam{i}" for i in range(args.cameras)))
    h = cfg.action_horizon
    dims = torch.arange(32).expand(b, -1) < 11
    return ModelBatch(obs, torch.randn(b, h, 32), dims, torch.zeros(b, h, dtype=torch.bool)).to(args.device)


def peak_gib(device: str) -> float | None:
    return torch.cuda.max_memory_allocated() / 2**30 if device.startswith("cuda") else None


def main(args: Args) -> dict:
    console = Console()
    torch.manual_seed(0)
    cfg = get_model_config(args.config)
    cuda = args.device.startswith("cuda")
    sync = torch.cuda.synchronize if cuda else None
    t = time.perf_counter()
    model = Pi05Model(cfg).to(args.device)
    if cuda:
        model = set_precision(model, "bfloat16")
    build_s = time.perf_counter() - t
    peft_model = apply_lora(model, LoraSettings())
    counts = trainable_counts(peft_model)
    trainable = [p for p in peft_model.parameters() if p.requires_grad]
    for p in trainable:  # adapters and fully trained modules keep fp32 master weights
        p.data = p.data.float()
    opt = torch.optim.AdamW(trainable, lr=2.5e-5, betas=(0.9, 0.95), weight_decay=1e-10)
    rows = []
    for b in args.train_batches:
        batch = batch_of(cfg, b, args)
        if cuda:
            torch.cuda.reset_peak_memory_stats()

        def step(batch: ModelBatch = batch) -> None:
            opt.zero_grad(set_to_none=True)
            with torch.autocast("cuda", dtype=torch.bfloat16, enabled=cuda):
                loss = peft_model.compute_loss(batch).mean()
            loss.backward()
            opt.step()

        try:
            ms = median_ms(step, args.repeats, sync)
            rows.append({"what": f"LoRA train step, batch {b}", "ms": ms, "peak_gib": peak_gib(args.device)})
        except torch.OutOfMemoryError:
            rows.append({"what": f"LoRA train step, batch {b}", "ms": None, "peak_gib": "OOM"})
            torch.cuda.empty_cache()
    merged = peft_model.merge_and_unload().eval()
    for b in args.sample_batches:
        obs = batch_of(cfg, b, args).obs
        if cuda:
            torch.cuda.reset_peak_memory_stats()

        def query(obs: Observation = obs) -> None:
            with torch.autocast("cuda", dtype=torch.bfloat16, enabled=cuda):
                merged.sample_actions(obs)

        ms = median_ms(query, args.repeats, sync)
        rows.append({"what": f"sample 10 steps, {b} robots batched", "ms": ms, "peak_gib": peak_gib(args.device)})
    gpu = torch.cuda.get_device_name() if cuda else platform.processor() or "cpu"
    result = {
        "benchmark": "gpu_pi05",
        "device": gpu,
        "torch": torch.__version__,
        "args": args_dict(args),
        "build_s": build_s,
        "trainable": counts,
        "rows": rows,
    }
    table = Table(title=f"{args.config} on {gpu}: {args.cameras} cameras, {args.prompt_tokens}-token prompt")
    for col in ("measurement", "ms", "peak GiB"):
        table.add_column(col)
    for r in rows:
        table.add_row(r["what"], "-" if r["ms"] is None else f"{r['ms']:.1f}", str(r["peak_gib"] or "-")[:6])
    console.print(table)
    console.print(f"trainable: {counts}")
    return save(result, args.out, console)


if __name__ == "__main__":
    main(tyro.cli(Args))
