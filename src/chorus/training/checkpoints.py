"""Training checkpoints: everything needed to serve the policy, and to resume training exactly.

::

    <runs>/<preset>/<exp_name>/checkpoints/<step>/
        COMPLETE                 written last: a directory without it is ignored (a crash mid-save)
        train_config.json        the resolved training configuration
        model/                   full weights: model.safetensors + config.json (full finetuning)
        adapter/                 or the PEFT adapter (LoRA) ...
        base/                    ... with the frozen base it adapts (hard-linked, so no extra space)
        ema.safetensors          EMA of the trained weights (when enabled; preferred for serving)
        norm_stats.json          per-robot normalisation stats
        robots.json              embodiment specs, roles and prompts, image slots and size
        tokenizer.model          PaliGemma's SentencePiece model (real π0.5 only)
        git.json                 the code's commit
        training_state/          optimizer.safetensors + .json, scheduler.json, rng.safetensors + .json,
                                 trainable.safetensors (LoRA), state.json (step, tuples seen)

Nothing here is a pickle: tensors are safetensors, everything else JSON.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import save_file
from torch import nn

from chorus.checkpoint import (  # reading lives below serving and training; re-exported for the trainer
    CHECKPOINTS,
    COMPLETE,
    ROBOTS_FILE,
    STATE,
    TRAIN_CONFIG,
    PolicyMeta,
    RobotCard,
    export_checkpoint,
    is_checkpoint,
    list_checkpoints,
    load_json,
    load_policy_model,
    load_tensors,
    load_weights,
    read_meta,
    resolve_checkpoint,
)
from chorus.data.stats import NORM_STATS_NAME, RobotStats, save_stats
from chorus.errors import ChorusError
from chorus.models.config import Pi05Config
from chorus.training.config import TrainConfig

__all__ = [
    "CHECKPOINTS",
    "COMPLETE",
    "ROBOTS_FILE",
    "STATE",
    "TRAIN_CONFIG",
    "PolicyMeta",
    "RobotCard",
    "export_checkpoint",
    "is_checkpoint",
    "list_checkpoints",
    "load_policy_model",
    "load_weights",
    "read_meta",
    "resolve_checkpoint",
]


# --------------------------------------------------------------------------------------------- locating
def run_dir(config: TrainConfig) -> Path:
    return Path(config.runs_dir) / config.name / config.exp_name


def prepare_run_dir(config: TrainConfig) -> Path:
    """The run directory: refuse to overwrite unless asked, require a checkpoint to resume."""
    run = run_dir(config)
    if config.resume:
        if not list_checkpoints(run):
            raise ChorusError(f"{run}: nothing to resume (no complete checkpoint); drop --resume to start anew")
        return run
    if run.exists() and any(run.iterdir()):
        if not config.overwrite:
            raise ChorusError(f"{run}: run directory exists; pass --overwrite to replace it or --resume to continue")
        shutil.rmtree(run)
    run.mkdir(parents=True, exist_ok=True)
    return run


def git_commit() -> dict[str, Any]:
    here = Path(__file__).resolve().parent
    try:
        sha = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5, check=True
        ).stdout.strip()
        dirty = bool(
            subprocess.run(
                ["git", "status", "--porcelain", "--untracked-files=no"],
                cwd=here,
                capture_output=True,
                text=True,
                timeout=5,
                check=True,
            ).stdout.strip()
        )
        return {"commit": sha, "dirty": dirty}
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}


# --------------------------------------------------------------------------------------- tensor state
def _flatten_optimizer(sd: dict[str, Any]) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    tensors, rest = {}, {"param_groups": sd["param_groups"], "state": {}}
    for idx, st in sd["state"].items():
        rest["state"][str(idx)] = {}
        for k, v in st.items():
            if isinstance(v, torch.Tensor):
                tensors[f"{idx}::{k}"] = v.detach().cpu().contiguous()
            else:
                rest["state"][str(idx)][k] = v
    return tensors, rest


def _unflatten_optimizer(tensors: dict[str, torch.Tensor], rest: dict[str, Any]) -> dict[str, Any]:
    def key(i: str) -> int | str:  # parameter ids (one process) or names (gathered from sharded processes)
        return int(i) if i.isdigit() else i

    state: dict[int | str, dict[str, Any]] = {key(i): dict(v) for i, v in rest["state"].items()}
    for name, t in tensors.items():
        i, k = name.rsplit("::", 1)
        state.setdefault(key(i), {})[k] = t
    return {"state": state, "param_groups": rest["param_groups"]}


def _rng_state() -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    tensors = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        for i, s in enumerate(torch.cuda.get_rng_state_all()):
            tensors[f"cuda.{i}"] = s
    kind, keys, pos, has_gauss, gauss = np.random.get_state()  # noqa: NPY002
    tensors["numpy.keys"] = torch.from_numpy(keys.astype(np.int64))
    py = random.getstate()
    return tensors, {"numpy": [kind, int(pos), int(has_gauss), float(gauss)], "python": [py[0], list(py[1]), py[2]]}


def _set_rng_state(tensors: dict[str, torch.Tensor], rest: dict[str, Any]) -> None:
    torch.set_rng_state(tensors["torch"])
    cuda = [tensors[k] for k in sorted(k for k in tensors if k.startswith("cuda."))]
    if cuda and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(cuda)
    kind, pos, has_gauss, gauss = rest["numpy"]
    np.random.set_state((kind, tensors["numpy.keys"].numpy().astype(np.uint32), pos, has_gauss, gauss))  # noqa: NPY002
    v, state, g = rest["python"]
    random.setstate((v, tuple(state), g))


def trainable_state(model: nn.Module) -> dict[str, torch.Tensor]:
    return {n: p.detach().cpu().contiguous() for n, p in model.named_parameters() if p.requires_grad}


def _link_or_copy(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def _write_json(path: Path, obj: Any) -> None:
    path.write_text(json.dumps(obj, indent=2) + "\n")


# ----------------------------------------------------------------------------------------------- saving
@dataclass
class CheckpointContent:
    """What a checkpoint holds besides the training state."""

    config: TrainConfig
    model_config: Pi05Config
    stats: dict[str, RobotStats]
    meta: PolicyMeta
    tokenizer_file: Path | None = None
    base_dir: Path | None = None  # LoRA: the run's saved base (model.safetensors + config.json)
    git: dict[str, Any] | None = None  # the code's commit when the run started (not when a checkpoint is saved)


def save_checkpoint(
    run: Path,
    step: int,
    content: CheckpointContent,
    *,
    model: nn.Module,
    optimizer_state: dict[str, Any],
    scheduler: Any,
    ema: dict[str, torch.Tensor] | None,
    counters: dict[str, Any],
    keep: int = 0,
    full_state: dict[str, torch.Tensor] | None = None,
) -> Path:
    """Write ``checkpoints/<step>/`` atomically (into a temporary directory, renamed when complete).

    ``model`` is the unwrapped model (a PeftModel under LoRA); ``full_state`` its weights gathered from
    sharded processes (FSDP), else they are read from ``model``."""
    from chorus.models.lora import save_adapter
    from chorus.models.weights import save_state

    root = run / CHECKPOINTS
    final, tmp = root / str(step), root / f".{step}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / STATE).mkdir(parents=True)
    cfg = content.config
    _write_json(tmp / TRAIN_CONFIG, {**cfg.to_json(), "model_config": content.model_config.to_dict()})
    if cfg.finetune == "lora":
        save_adapter(model, tmp / "adapter", cfg.lora)
        if content.base_dir is None:
            raise ChorusError("a LoRA checkpoint needs the base it adapts")
        for f in ("model.safetensors", "config.json"):
            _link_or_copy(content.base_dir / f, tmp / "base" / f)
        save_file(trainable_state(model), str(tmp / STATE / "trainable.safetensors"))
    else:
        save_state(full_state if full_state is not None else model.state_dict(), content.model_config, tmp / "model")
    if ema is not None:
        save_file({k: v.contiguous() for k, v in ema.items()}, str(tmp / "ema.safetensors"))
    save_stats(tmp / NORM_STATS_NAME, content.stats)
    _write_json(tmp / ROBOTS_FILE, content.meta.to_json())
    if content.tokenizer_file is not None:
        shutil.copy2(content.tokenizer_file, tmp / "tokenizer.model")
    _write_json(tmp / "git.json", content.git if content.git is not None else git_commit())
    opt_t, opt_rest = _flatten_optimizer(optimizer_state)
    save_file(opt_t, str(tmp / STATE / "optimizer.safetensors"))
    _write_json(tmp / STATE / "optimizer.json", opt_rest)
    _write_json(tmp / STATE / "scheduler.json", scheduler.state_dict())
    rng_t, rng_rest = _rng_state()
    save_file(rng_t, str(tmp / STATE / "rng.safetensors"))
    _write_json(tmp / STATE / "rng.json", rng_rest)
    _write_json(tmp / STATE / "state.json", {"step": step, **counters})
    (tmp / COMPLETE).write_text(f"{step}\n")
    shutil.rmtree(final, ignore_errors=True)
    tmp.rename(final)
    if keep > 0:
        for old in list_checkpoints(run)[:-keep]:
            shutil.rmtree(old, ignore_errors=True)
    return final


# ---------------------------------------------------------------------------------------------- loading
def read_train_config(ckpt: Path) -> tuple[TrainConfig, Pi05Config]:
    obj = load_json(ckpt / TRAIN_CONFIG)
    mc = obj.pop("model_config", None)
    if mc is None:
        raise ChorusError(f"{ckpt / TRAIN_CONFIG}: no model_config")
    return TrainConfig.from_json(obj), Pi05Config.from_dict(mc)


@dataclass
class TrainingState:
    weights: dict[str, torch.Tensor]  # the trained weights by parameter name
    optimizer: dict[str, Any]
    scheduler: dict[str, Any]
    counters: dict[str, Any]  # step, tuples seen, seconds trained
    ema: dict[str, torch.Tensor] | None


def load_training_state(ckpt: Path, finetune: str) -> TrainingState:
    """Read what resuming needs from ``ckpt`` and restore the global RNGs."""
    from chorus.models.weights import load_pretrained

    if finetune == "lora":
        weights = load_tensors(ckpt / STATE / "trainable.safetensors")
    else:
        loaded, _ = load_pretrained(ckpt / "model", strict=True)
        weights = {n: p.detach() for n, p in loaded.named_parameters()}
    opt = _unflatten_optimizer(
        load_tensors(ckpt / STATE / "optimizer.safetensors"), load_json(ckpt / STATE / "optimizer.json")
    )
    _set_rng_state(load_tensors(ckpt / STATE / "rng.safetensors"), load_json(ckpt / STATE / "rng.json"))
    ema = load_tensors(ckpt / "ema.safetensors") if (ckpt / "ema.safetensors").is_file() else None
    return TrainingState(
        weights, opt, load_json(ckpt / STATE / "scheduler.json"), load_json(ckpt / STATE / "state.json"), ema
    )


def restore(state: TrainingState, ckpt: Path, *, model: nn.Module, optimizer: torch.optim.Optimizer, scheduler: Any,
            finetune: str, sharded: bool) -> None:  # fmt: skip
    """Put ``state`` into the (unwrapped, or FSDP-sharded) model, the optimizer and the scheduler."""
    params = dict(model.named_parameters())
    names = {n for n, p in params.items() if p.requires_grad} if finetune == "lora" else set(params)
    if set(state.weights) != names:
        missing, extra = sorted(names - set(state.weights)), sorted(set(state.weights) - names)
        raise ChorusError(
            f"{ckpt}: weights do not match this run's model (missing {missing[:2]}, unexpected {extra[:2]}); "
            "was the preset or model changed since?"
        )
    try:
        if sharded:
            from torch.distributed.checkpoint.state_dict import StateDictOptions, set_state_dict

            set_state_dict(
                model,
                optimizer,
                model_state_dict=state.weights,
                optim_state_dict=state.optimizer,
                # strict=False: parameters that never receive a gradient have no optimizer state (names
                # were checked above).
                options=StateDictOptions(full_state_dict=True, strict=False),
            )
        else:
            with torch.no_grad():
                for n in names:
                    params[n].copy_(state.weights[n])
            optimizer.load_state_dict(state.optimizer)
        scheduler.load_state_dict(state.scheduler)
    except (ValueError, KeyError, RuntimeError) as e:
        raise ChorusError(f"{ckpt}: optimizer state does not fit ({e})") from None
