"""Multi-process training under ``torchrun``: process group, device, data-parallel wrapping.

``torchrun --nproc-per-node 8 -m chorus.cli train pi05_handover --exp-name run1`` gives every process
its ``RANK``/``WORLD_SIZE``/``LOCAL_RANK``; a plain ``chorus train`` is a world of one. NCCL on GPUs,
gloo on CPUs (which is how the tests run two processes on a laptop).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import torch
import torch.distributed as dist
from torch import nn

from chorus.errors import ChorusError


@dataclass(frozen=True)
class DistInfo:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1


def pick_device(name: str, local_rank: int = 0) -> torch.device:
    if name == "auto":
        return torch.device("cuda", local_rank) if torch.cuda.is_available() else torch.device("cpu")
    dev = torch.device(name)
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ChorusError("device 'cuda' asked for, but torch sees no GPU (use --device cpu)")
        return torch.device("cuda", local_rank if dev.index is None else dev.index)
    return dev


def init_distributed(device: str = "auto") -> DistInfo:
    """Join the process group torchrun describes in the environment (a no-op for a single process)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    dev = pick_device(device, local)
    if world > 1 and not dist.is_initialized():
        if dev.type == "cuda":
            torch.cuda.set_device(dev)
        dist.init_process_group("nccl" if dev.type == "cuda" else "gloo", rank=rank, world_size=world)
    return DistInfo(rank, world, local, dev)


def shutdown(info: DistInfo) -> None:
    if info.enabled and dist.is_initialized():
        dist.destroy_process_group()


def wrap_model(model: nn.Module, info: DistInfo, strategy: str) -> nn.Module:
    """DDP (every process holds the whole model) or FSDP2 (``fully_shard``: parameters, gradients and
    optimizer state sharded across processes; vision layers sharded one by one, the two Gemma streams
    as a whole, since their layers are driven jointly rather than through their own ``forward``)."""
    if not info.enabled:
        return model
    if strategy == "ddp":
        ids = [info.device.index] if info.device.type == "cuda" else None
        # Some parameters never get a gradient (the VLM's last-layer queries, MLP and final norm shape no
        # key or value the action expert reads), which plain DDP would take for an error.
        return nn.parallel.DistributedDataParallel(model, device_ids=ids, find_unused_parameters=True)
    if strategy == "fsdp":
        from torch.distributed.fsdp import fully_shard

        for m in model.modules():
            if type(m).__name__ == "SiglipLayer":
                fully_shard(m)
        fully_shard(model)
        return model
    raise ChorusError(f"unknown strategy '{strategy}' (ddp or fsdp)")


def barrier(info: DistInfo) -> None:
    if info.enabled:
        dist.barrier()


def all_mean(values: torch.Tensor, info: DistInfo) -> torch.Tensor:
    """Mean of a tensor over all processes (for logging)."""
    if not info.enabled:
        return values
    v = values.detach().clone()
    dist.all_reduce(v)
    return v / info.world_size


def broadcast_flag(flag: bool, info: DistInfo) -> bool:
    """Rank 0's decision, everywhere (e.g. a failure that must stop every process)."""
    if not info.enabled:
        return flag
    t = torch.tensor([int(flag)], device=info.device if info.device.type == "cuda" else "cpu")
    dist.broadcast(t, 0)
    return bool(t.item())
