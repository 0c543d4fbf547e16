"""The backbone's cost: pi05_tiny training and sampling on this CPU; pi05's size and FLOPs per query.

    python benchmarks/model.py [--config pi05_tiny] [--batch-size 32] [--repeats 5] [--threads 2]
                               [--out benchmarks/results/model.json]

Measured side by side in one run, so the ratios are what to read:
  * forward+backward of the flow-matching loss per batch (two 64 px cameras, a real identity prompt with
    an 11-D state, H=50):
    one joint pass, 4 noise draws through the cached prefix, and under bf16 autocast;
  * sampling per query (10 Euler steps) with the prefix KV cache vs re-encoding it each step, batch 1 and 4;
  * the attention kernel alone: PyTorch SDPA vs the explicit softmax(QKᵀ)V at the model's sizes;
  * parameters (counted on the meta device) and analytic FLOPs per query of full-size pi05 for 1–3 cameras.
Prints tables and writes JSON.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
import tyro
from rich.console import Console
from rich.table import Table

from chorus.models import ModelBatch, Pi05Model, get_model_config
from chorus.models.flops import count_parameters, query_cost
from chorus.models.inputs import ModelInputs
from chorus.models.pi05.attention import additive_mask, attend
from common import args_dict, machine, median_ms, save


@dataclass(frozen=True)
class Args:
    config: str = "pi05_tiny"  # model config timed on this machine
    batch_size: int = 32  # training batch
    cameras: int = 2
    repeats: int = 5  # timed repeats per measurement (after one warm-up); the median is reported
    threads: int = 2  # torch intra-op threads
    out: Path = Path("benchmarks/results/model.json")


PROMPT = "<Kinova> right Task: lift the basket together and place it on the mat"


def fake_batch(cfg, b: int, cameras: int) -> ModelBatch:
    """A batch through the real input step: uint8 camera frames, an identity prompt, an 11-D state."""
    s, h = cfg.vision.image_size, cfg.action_horizon
    dims = torch.arange(cfg.action_dim).expand(b, -1) < 11
    raw = {
        "images": {f"cam{i}": torch.randint(0, 256, (b, s, s, 3), dtype=torch.uint8) for i in range(cameras)},
        "image_masks": {f"cam{i}": torch.ones(b, dtype=torch.bool) for i in range(cameras)},
        "state": torch.rand(b, cfg.action_dim) * 2 - 1,
        "state_dim_mask": dims,
        "prompt": [PROMPT] * b,
        "actions": torch.randn(b, h, cfg.action_dim),
        "action_dim_mask": dims,
        "action_is_pad": torch.zeros(b, h, dtype=torch.bool),
    }
    return ModelInputs(cfg)(raw)


def eager_attend(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    rep = q.shape[1] // k.shape[1]
    k, v = k.repeat_interleave(rep, dim=1), v.repeat_interleave(rep, dim=1)
    w = torch.softmax(q @ k.transpose(-1, -2) / q.shape[-1] ** 0.5 + additive_mask(mask, q.dtype), dim=-1)
    return (w @ v).transpose(1, 2).flatten(2)


def main(args: Args) -> dict:
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    console = Console()
    cfg = get_model_config(args.config)
    model = Pi05Model(cfg)
    batch = fake_batch(cfg, args.batch_size, args.cameras)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)

    def train_step(draws: int = 1, autocast: bool = False) -> None:
        opt.zero_grad(set_to_none=True)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
            loss = model.compute_loss(batch, noise_draws=draws).mean()
        loss.backward()
        opt.step()

    train = {
        "joint pass": median_ms(train_step, args.repeats),
        "4 noise draws, cached prefix": median_ms(lambda: train_step(4), args.repeats),
        "joint pass, bf16 autocast": median_ms(lambda: train_step(autocast=True), args.repeats),
    }
    model.eval()
    sample = {}
    for b in (1, 4):
        obs = fake_batch(cfg, b, args.cameras).obs
        sample[f"batch {b}, KV cache"] = median_ms(lambda o=obs: model.sample_actions(o), args.repeats)
        sample[f"batch {b}, no cache"] = median_ms(lambda o=obs: model.sample_actions(o, use_cache=False), args.repeats)

    # The attention kernel alone, at the joint pass's shapes: (B, N, T, hd) queries over T keys.
    t = args.cameras * cfg.vision.num_tokens + batch.obs.tokens.shape[1] + cfg.action_horizon
    q = torch.randn(args.batch_size, cfg.vlm.num_heads, t, cfg.vlm.head_dim)
    k = torch.randn(args.batch_size, cfg.vlm.num_kv_heads, t, cfg.vlm.head_dim)
    v = torch.randn_like(k)
    mask = torch.ones(args.batch_size, t, t, dtype=torch.bool)
    kernel = {
        "SDPA": median_ms(lambda: attend(q, k, v, mask), args.repeats),
        "explicit softmax": median_ms(lambda: eager_attend(q, k, v, mask), args.repeats),
    }

    full = get_model_config("pi05")
    params = count_parameters(full)
    flops = []
    for c in (1, 2, 3):
        qc = query_cost(full, cameras=c)
        flops.append(
            {
                "cameras": c,
                "prefix_tokens": qc.prefix_tokens,
                "vision_gflop": qc.vision / 1e9,
                "prefix_gflop": qc.prefix / 1e9,
                "expert_gflop_10_steps": qc.steps * qc.expert_per_step / 1e9,
                "total_gflop": qc.total / 1e9,
            }
        )
    tiny_params = count_parameters(cfg)["total"]

    result = {
        "benchmark": "model",
        "args": args_dict(args),
        "machine": machine(),
        "config": args.config,
        "params": tiny_params,
        "tokens_per_sample": t,
        "train_ms_per_batch": train,
        "sample_ms_per_call": sample,
        "attention_kernel_ms": kernel,
        "pi05_params": params,
        "pi05_flops_per_query": flops,
    }

    tt = Table(title=f"{args.config} ({tiny_params / 1e6:.2f} M params), {args.cameras} cameras, {t} tokens/sample")
    for col in ("measurement", "ms", "vs first row", "samples/s"):
        tt.add_column(col)
    base = train["joint pass"]
    for name, ms in train.items():
        tt.add_row(
            f"train step, batch {args.batch_size}: {name}",
            f"{ms:.0f}",
            f"{ms / base:.2f}x",
            f"{args.batch_size / ms * 1e3:.0f}",
        )
    base = sample["batch 1, KV cache"]
    for name, ms in sample.items():
        b = int(name.split()[1].rstrip(","))
        tt.add_row(f"sample, {name}", f"{ms:.1f}", f"{ms / base:.2f}x", f"{b / ms * 1e3:.0f}")
    base = kernel["SDPA"]
    for name, ms in kernel.items():
        tt.add_row(f"attention kernel, batch {args.batch_size}: {name}", f"{ms:.1f}", f"{ms / base:.2f}x", "-")
    console.print(tt)

    ft = Table(
        title=f"pi05 (full size): {params['total'] / 1e9:.2f} B parameters; per query, 10 steps, 200-token prompt"
    )
    for col in ("cameras", "prefix tokens", "vision GFLOP", "VLM prefix GFLOP", "expert GFLOP (10 steps)", "total"):
        ft.add_column(col)
    for r in flops:
        ft.add_row(
            str(r["cameras"]),
            str(r["prefix_tokens"]),
            f"{r['vision_gflop']:.0f}",
            f"{r['prefix_gflop']:.0f}",
            f"{r['expert_gflop_10_steps']:.0f}",
            f"{r['total_gflop']:.0f}",
        )
    console.print(ft)
    pt = Table(title="pi05 parameters by module")
    pt.add_column("module")
    pt.add_column("parameters")
    for k, n in params.items():
        pt.add_row(k, f"{n:,}")
    console.print(pt)
    return save(result, args.out, console)


if __name__ == "__main__":
    main(tyro.cli(Args))
