"""The training loop: robot-sampled batches -> transforms -> flow-matching loss -> AdamW, with
checkpoints that serve and resume.

One process, or one per device under ``torchrun`` (only rank 0 logs and saves).
"""

from __future__ import annotations

import contextlib
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from torch import nn
from torch.utils.data import default_collate

from chorus.console import console, err_console, table
from chorus.errors import ChorusError
from chorus.models.config import Pi05Config, get_model_config, same_architecture
from chorus.models.inputs import ModelInputs, make_tokenizer
from chorus.models.pi05.model import ModelBatch, Pi05Model
from chorus.models.tokenizer import find_tokenizer_file
from chorus.training import checkpoints as ck
from chorus.training.config import TrainConfig, check_config, micro_batch
from chorus.training.data import (
    Slice,
    TrainData,
    build_data,
    describe,
    make_loader,
    random_shift,
    step_generator,
    training_root,
    warn_unused_robots,
)
from chorus.training.distributed import DistInfo, all_mean, barrier, init_distributed, shutdown, wrap_model
from chorus.training.logging import METRICS_FILE, MetricsLogger, plot_loss_curve
from chorus.training.schedule import make_optimizer, make_scheduler


@dataclass
class TrainResult:
    run: Path
    steps: int  # optimizer steps taken in total
    final_loss: float  # mean training loss of the last logged window
    val: dict[str, float] = field(default_factory=dict)  # last per-robot validation loss
    checkpoint: Path | None = None
    seconds: float = 0.0
    tuples_per_s: float = 0.0


# ---------------------------------------------------------------------------------------------- model
def build_base(config: TrainConfig, device: torch.device) -> tuple[Pi05Model, Path | None]:
    """The model training starts from -> (plain Pi05Model, directory holding its tokenizer file or None)."""
    wanted = get_model_config(config.model)
    if config.init is None:
        return Pi05Model(wanted).to(device), None
    init = Path(config.init)
    if not init.exists():
        hint = " (train it with `chorus train pretrain_tiny --exp-name base`)" if "tiny" in config.model else ""
        raise ChorusError(f"{init}: the initial weights (--init) do not exist{hint}")
    model, src = ck.load_weights(init, device=str(device))
    model.train()
    if not same_architecture(model.config, wanted):
        raise ChorusError(
            f"{init}: holds a different model than '{config.model}' (set --model to the config it was trained with)"
        )
    return model, src


def _tokenizer_file(config: Pi05Config, src: Path | None) -> Path | None:
    if config.tokenizer != "paligemma":
        return None
    if src is None:
        raise ChorusError("a PaliGemma-tokenizer model needs --init pointing at weights with paligemma_tokenizer.model")
    return find_tokenizer_file(src)


def _trainable(model: nn.Module) -> list[tuple[str, nn.Parameter]]:
    return [(n, p) for n, p in model.named_parameters() if p.requires_grad]


# ---------------------------------------------------------------------------------------------- steps
def _micro_inputs(
    batch: dict[str, Any], inputs: ModelInputs, cfg: TrainConfig, step: int, a: int, b: int, device: torch.device
) -> tuple[ModelBatch, torch.Tensor, torch.Tensor]:
    """One micro-batch as the model takes it, with its slice (global positions a..b) of the step's
    augmentation shifts, noise and flow times, all drawn for the whole effective batch."""
    model_cfg = inputs.config
    k, n = cfg.noise_draws, cfg.batch_size
    if cfg.data.augment_shift > 0:
        pad = cfg.data.augment_shift
        slots = sorted(batch["images"])
        offs = torch.randint(0, 2 * pad + 1, (n, len(slots), 2), generator=step_generator(cfg.seed, step, 2))
        batch = {**batch, "images": random_shift(batch["images"], pad, offs[a:b])}
    if cfg.data.state_dropout > 0:
        drop = torch.rand(n, generator=step_generator(cfg.seed, step, 4)) < cfg.data.state_dropout  # (n,)
        batch = {**batch, "state_dim_mask": batch["state_dim_mask"] & ~drop[a:b, None]}  # (B, 32)
    if cfg.data.state_noise > 0:
        mask = batch["state_dim_mask"]  # (B, 32): padded (and dropped) dims stay as they are
        jitter = torch.randn(n, mask.shape[-1], generator=step_generator(cfg.seed, step, 5))[a:b]  # (B, 32)
        batch = {**batch, "state": batch["state"] + cfg.data.state_noise * jitter * mask}
    mb = inputs(batch).to(device)
    noise = torch.randn(
        n * k, model_cfg.action_horizon, model_cfg.action_dim, generator=step_generator(cfg.seed, step, 1)
    )
    rng = np.random.default_rng([cfg.seed, step, 1])
    tau = torch.from_numpy(rng.beta(*model_cfg.time_beta, size=n * k).astype(np.float32)) * 0.999 + 0.001
    return mb, noise[a * k : b * k].to(device), tau[a * k : b * k].to(device)


class EMA:
    """Exponential moving average of the trained parameters (fp32, on the training device)."""

    def __init__(self, model: nn.Module, decay: float, state: dict[str, torch.Tensor] | None = None) -> None:
        self.decay = decay
        self.params = dict(_trainable(model))
        if state is not None:
            self.shadow = {n: state[n].to(p.device, torch.float32).clone() for n, p in self.params.items()}
        else:
            self.shadow = {n: p.detach().float().clone() for n, p in self.params.items()}

    @torch.no_grad()
    def update(self) -> None:
        for n, p in self.params.items():
            self.shadow[n].lerp_(p.detach().float(), 1.0 - self.decay)

    def state(self) -> dict[str, torch.Tensor]:
        return {n: v.cpu() for n, v in self.shadow.items()}


def _autocast(cfg: TrainConfig, device: torch.device):
    if cfg.precision == "float32":
        return contextlib.nullcontext()
    if cfg.precision == "auto" and (device.type != "cuda" or not torch.cuda.is_bf16_supported()):
        return contextlib.nullcontext()
    return torch.autocast(device_type=device.type, dtype=torch.bfloat16)


@torch.no_grad()
def validate(
    model: nn.Module, data: TrainData, inputs: ModelInputs, cfg: TrainConfig, sl: Slice, device: torch.device
) -> dict[str, float]:
    """Mean flow-matching loss per robot on held-out episodes: fixed tuples, noise and times, so the
    curve moves only with the weights."""
    if data.val is None:
        return {}
    model.eval()
    out = {}
    g = step_generator(cfg.seed, 0, 3)
    for name, (lo, hi) in data.val.robot_ranges.items():
        if hi <= lo:
            continue
        n = min(hi - lo, cfg.val_batches * sl.micro)
        idx = (lo + torch.randperm(hi - lo, generator=g)[:n]).tolist()
        losses = []
        for i in range(0, n, sl.micro):
            items = [data.val[j] for j in idx[i : i + sl.micro]]
            mb = inputs(default_collate(items)).to(device)
            b = len(items)
            noise = torch.randn(b, *mb.actions.shape[1:], generator=g).to(device)
            time = (torch.rand(b, generator=g) * 0.998 + 0.001).to(device)
            with _autocast(cfg, device):
                losses.append(model(mb, noise=noise, time=time).float().sum())
        out[name] = float(torch.stack(losses).sum() / n)
    model.train()
    return out


# ---------------------------------------------------------------------------------------------- train
def train(config: TrainConfig, *, show_progress: bool = True) -> TrainResult:
    """Run (or resume) one training run; returns what it did. Raises ChorusError on bad input."""
    check_config(config)
    info = init_distributed(config.device)
    try:
        return _train(config, info, show_progress=show_progress)
    finally:
        shutdown(info)


def train_to_completion(config: TrainConfig, *, show_progress: bool = True) -> Path:
    """Train ``config``'s run to its last step, continuing where an interrupted run of the same configuration
    stopped (its newest checkpoint) and returning at once when that run already finished; a run directory
    made by another configuration is replaced. -> the run directory. For callers that retrain on demand
    (the experiment harness), so that a training stopped part-way costs only the steps since its last save."""
    base = config.replace(overwrite=False, resume=False)
    run = ck.run_dir(base)
    found = ck.list_checkpoints(run)
    if found:
        saved, _ = ck.read_train_config(found[-1])
        if saved.replace(overwrite=False, resume=False) == base:
            if int(found[-1].name) >= base.num_steps:
                return run
            console.print(f"continuing {run} from step {found[-1].name} of {base.num_steps}")
            return train(base.replace(resume=True), show_progress=show_progress).run
    return train(base.replace(overwrite=True), show_progress=show_progress).run


def fitted_accumulation(cfg: TrainConfig, info: DistInfo, root: Path) -> tuple[int, str | None]:
    """``cfg.grad_accum``, or with ``gpu_memory`` set, the accumulation at which the largest micro-batch
    fits the card by the memory plan (chorus.models.memory) -> (accumulation, a line saying so)."""
    if not cfg.gpu_memory:
        return cfg.grad_accum, None
    from chorus.data.corpus import open_source
    from chorus.models.config import get_model_config
    from chorus.models.memory import GB, MemorySettings, fit, parse_bytes
    from chorus.transforms import team_slots

    device = info.device
    if cfg.gpu_memory == "auto":
        if device.type != "cuda":
            return cfg.grad_accum, f"gpu_memory auto: no CUDA device, grad_accum {cfg.grad_accum} as given"
        budget = float(torch.cuda.get_device_properties(device).total_memory)
    else:
        budget = parse_bytes(cfg.gpu_memory)
    autocast = cfg.precision == "bfloat16" or (
        cfg.precision == "auto" and device.type == "cuda" and torch.cuda.is_bf16_supported()
    )
    cameras = len(team_slots([r.spec for r in open_source(root, check_videos=False).robots]))
    settings = MemorySettings(
        finetune=cfg.finetune,
        precision="bf16" if autocast else "fp32",
        checkpointing=cfg.activation_checkpointing,
        cameras=cameras,
        noise_draws=cfg.noise_draws,
        lora=cfg.lora,
    )
    model_cfg = get_model_config(cfg.model)
    fitted = fit(model_cfg, settings, effective_batch=cfg.batch_size, budget=budget, world_size=info.world_size)
    if fitted is None:
        raise ChorusError(
            f"{cfg.model} does not fit {budget / GB:.1f} GB even at one tuple per forward (`chorus model memory "
            f"{cfg.model} --batch {cfg.batch_size} --budget {budget / GB:.0f}GB` shows where it goes); try "
            "--activation-checkpointing or --finetune lora"
        )
    micro, accum, plan = fitted
    return accum, (
        f"memory plan: {micro} tuple(s) per forward x {accum} accumulation step(s) fits {budget / GB:.1f} GB "
        f"(planned peak {plan.peak / GB:.1f} GB)"
    )


def _train(cfg: TrainConfig, info: DistInfo, *, show_progress: bool) -> TrainResult:
    t_start = time.perf_counter()
    micro_batch(cfg, info.world_size)  # the batch must split before anything is written
    run = ck.run_dir(cfg)
    if info.is_main:
        ck.prepare_run_dir(cfg)
    barrier(info)
    if cfg.resume:
        # The run's own record wins over the command line for everything but how long to train.
        saved, _ = ck.read_train_config(ck.resolve_checkpoint(run))
        if saved.replace(num_steps=cfg.num_steps, resume=True, overwrite=False) != cfg.replace(overwrite=False):
            err_console.print("note: resuming with the run's saved configuration (only num_steps may change)")
        cfg = saved.replace(num_steps=cfg.num_steps, resume=True, overwrite=False)
    root = training_root(cfg, run, is_main=info.is_main)
    barrier(info)
    asked = cfg  # what the run records; it runs with the accumulation that fits the card
    accum, fit_note = fitted_accumulation(cfg, info, root)
    cfg = cfg.replace(grad_accum=accum)
    micro = micro_batch(cfg, info.world_size)
    sl = Slice(info.rank, info.world_size, cfg.grad_accum, micro)
    if fit_note and info.is_main:
        console.print(fit_note)

    # -------------------------------------------------------------------------------- model and data
    device = info.device
    # What draws from torch's global generator (a fresh model, the LoRA matrices' initialisation) draws
    # from this seed, not from wherever earlier work in the process left it; a resumed run then restores
    # the generator's state from its checkpoint.
    torch.manual_seed(cfg.seed)
    if cfg.resume and cfg.finetune == "lora" and (run / "base").is_dir():
        from chorus.models.weights import load_pretrained

        base, _ = load_pretrained(run / "base", device=str(device))
        src = ck.resolve_checkpoint(run)
    else:
        base, src = build_base(cfg, device)
    base.activation_checkpointing = cfg.activation_checkpointing
    model_cfg = base.config
    data = build_data(cfg, root, model_cfg.action_horizon)
    warn_unused_robots(data)
    tok_file = _tokenizer_file(model_cfg, src)
    inputs = ModelInputs(model_cfg, make_tokenizer(model_cfg, tok_file))
    _check_inputs(data, inputs)
    base_dir = None
    if cfg.finetune == "lora":
        from chorus.models.lora import apply_lora
        from chorus.models.weights import save_pretrained

        base_dir = run / "base"
        if info.is_main and not (base_dir / "model.safetensors").is_file():
            save_pretrained(base, base_dir)
        model: nn.Module = apply_lora(base, cfg.lora)
    else:
        model = base
    model.train()
    sharded = info.enabled and cfg.strategy == "fsdp"
    wrapped = wrap_model(model, info, cfg.strategy)  # before the optimizer: FSDP replaces the parameters
    named = _trainable(model)
    optimizer = make_optimizer([p for _, p in named], cfg.optim)
    scheduler = make_scheduler(optimizer, cfg.optim)
    start, counters, ema_state = 0, {"tuples": 0, "seconds": 0.0}, None
    if cfg.resume:
        ckpt = ck.resolve_checkpoint(run)
        state = ck.load_training_state(ckpt, cfg.finetune)
        ck.restore(state, ckpt, model=model, optimizer=optimizer, scheduler=scheduler, finetune=cfg.finetune,
                   sharded=sharded)  # fmt: skip
        counters, ema_state = dict(state.counters), state.ema
        start = int(counters.pop("step"))
        if start >= cfg.num_steps:
            raise ChorusError(f"{run}: already trained {start} steps; pass a larger --num-steps to continue")
    ema = EMA(model, cfg.ema_decay, ema_state) if cfg.ema_decay is not None else None
    meta = _policy_meta(data, cfg)
    content = ck.CheckpointContent(asked, model_cfg, data.stats, meta, tok_file, base_dir, git=ck.git_commit())
    logger = MetricsLogger(run, config=asked.to_json(), wandb=cfg.wandb, resume=cfg.resume) if info.is_main else None
    if info.is_main:
        _print_plan(cfg, data, model, info, micro, start, run)

    # ------------------------------------------------------------------------------------- the loop
    loader = make_loader(data, cfg, sl, start)
    batches = iter(loader)
    bar = Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("loss {task.fields[loss]}  lr {task.fields[lr]}  {task.fields[rate]} tuples/s"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=err_console,
        disable=not (show_progress and info.is_main),
    )
    window: list[float] = []
    look_window: list[float] = []  # the image read-out's part of the loss (with --look-weight)
    last_val: dict[str, float] = {}
    last_ckpt: Path | None = None
    loss_log = float("nan")
    t_loop = time.perf_counter()
    with bar:
        task = bar.add_task(f"train {cfg.name}", total=cfg.num_steps, completed=start, loss="-", lr="-", rate="-")
        for step in range(start, cfg.num_steps):
            step_loss = torch.zeros((), device=device)
            for k in range(cfg.grad_accum):
                batch = next(batches)
                a, b = sl.bounds(k)
                mb, noise, tau = _micro_inputs(batch, inputs, cfg, step, a, b, device)
                sync = k == cfg.grad_accum - 1 or not info.enabled or cfg.strategy != "ddp"
                ctx = contextlib.nullcontext() if sync else wrapped.no_sync()
                with ctx, _autocast(cfg, device):
                    loss = (
                        wrapped(
                            mb,
                            noise=noise,
                            time=tau,
                            noise_draws=cfg.noise_draws,
                            look_weight=cfg.look_weight,
                            look_pool=cfg.look_pool,
                        )
                        .float()
                        .mean()
                    )
                    (loss / cfg.grad_accum).backward()
                step_loss += loss.detach() / cfg.grad_accum
            if cfg.optim.clip_grad_norm > 0:
                gnorm = torch.nn.utils.clip_grad_norm_([p for _, p in named], cfg.optim.clip_grad_norm)
                gnorm = gnorm.full_tensor() if hasattr(gnorm, "full_tensor") else gnorm  # a DTensor under FSDP
            else:
                gnorm = torch.zeros(())
            optimizer.step()
            scheduler.step()
            optimizer.zero_grad(set_to_none=True)
            if ema is not None:
                ema.update()
            done = step + 1
            loss_all = float(all_mean(step_loss, info))
            if not math.isfinite(loss_all):
                raise ChorusError(f"step {done}: the loss is {loss_all}; lower --optim.peak-lr or check the data")
            window.append(loss_all)
            if cfg.look_weight > 0 and getattr(model, "last_look_loss", None) is not None:
                look_window.append(float(model.last_look_loss))
            counters["tuples"] += cfg.batch_size
            elapsed = counters["seconds"] + time.perf_counter() - t_loop
            rate = (done - start) * cfg.batch_size / max(time.perf_counter() - t_loop, 1e-9)
            lr = scheduler.get_last_lr()[0]
            if done % cfg.log_every == 0 or done == cfg.num_steps:
                loss_log = sum(window) / len(window)
                window = []
                extra = {"train/look_loss": sum(look_window) / len(look_window)} if look_window else {}
                look_window = []
                if logger is not None:
                    logger.log(
                        done,
                        {
                            "train/loss": loss_log,
                            "train/lr": lr,
                            "train/grad_norm": float(gnorm),
                            "train/tuples_per_s": rate,
                        }
                        | extra,
                    )
            if cfg.val_every > 0 and (done % cfg.val_every == 0 or done == cfg.num_steps):
                last_val = validate(wrapped, data, inputs, cfg, sl, device)
                if logger is not None and last_val:
                    logger.log(done, {f"val/{k}": v for k, v in last_val.items()} | {"val/mean": _mean(last_val)})
            if done % cfg.save_every == 0 or done == cfg.num_steps:
                full_state, opt_state = _gather(model, optimizer, sharded)
                if info.is_main:
                    last_ckpt = ck.save_checkpoint(
                        run,
                        done,
                        content,
                        model=model,
                        optimizer_state=opt_state,
                        full_state=full_state,
                        scheduler=scheduler,
                        ema=ema.state() if ema is not None else None,
                        counters={"tuples": counters["tuples"], "seconds": elapsed},
                        keep=cfg.keep_checkpoints,
                    )
                barrier(info)
            bar.update(task, completed=done, loss=f"{loss_all:.4f}", lr=f"{lr:.2e}", rate=f"{rate:.0f}")
    seconds = time.perf_counter() - t_start
    result = TrainResult(
        run,
        cfg.num_steps,
        loss_log,
        last_val,
        last_ckpt,
        seconds,
        (cfg.num_steps - start) * cfg.batch_size / max(time.perf_counter() - t_loop, 1e-9),
    )
    if logger is not None:
        logger.close()
        plot_loss_curve(run / METRICS_FILE, run / "loss_curve.png", title=f"{cfg.name}/{cfg.exp_name}")
        _print_result(result)
    return result


def _gather(model: nn.Module, optimizer: torch.optim.Optimizer, sharded: bool) -> tuple[dict | None, dict]:
    """Full weights and optimizer state for saving (every process takes part when sharded)."""
    if not sharded:
        return None, optimizer.state_dict()
    from torch.distributed.checkpoint.state_dict import StateDictOptions, get_state_dict

    return get_state_dict(model, optimizer, options=StateDictOptions(full_state_dict=True, cpu_offload=True))


def _mean(d: dict[str, float]) -> float:
    return sum(d.values()) / len(d)


def _check_inputs(data: TrainData, inputs: ModelInputs) -> None:
    """One tuple per robot through the model's input step now, so a mismatch is a one-line error at
    the start (a prompt over the token budget, an action chunk of the wrong length) rather than mid-run."""
    for name, (lo, hi) in data.train.robot_ranges.items():
        if hi > lo:
            try:
                inputs(default_collate([data.train[lo]]))
            except ChorusError as e:
                raise ChorusError(f"robot '{name}': {e}") from None


def _policy_meta(data: TrainData, cfg: TrainConfig) -> ck.PolicyMeta:
    trained = set(cfg.data.robots) if cfg.data.robots else {r.name for r in data.source.robots}
    robots = tuple(
        ck.RobotCard(r.name, r.spec, r.entry.role, r.identity, r.task) for r in data.source.robots if r.name in trained
    )  # a policy serves only the robots it was trained for
    return ck.PolicyMeta(
        robots,
        data.train.slots,
        data.train.image_hw,
        cfg.data.norm_mode,
        "team" if data.source.paired else "corpus",
        data.source.name,
        tuple(cfg.data.delta_groups),
        cfg.data.min_spread,
        cfg.data.blind,
    )


def _print_plan(
    cfg: TrainConfig, data: TrainData, model: nn.Module, info: DistInfo, micro: int, start: int, run: Path
) -> None:
    n_train = sum(p.numel() for _, p in _trainable(model))
    n_all = sum(p.numel() for p in model.parameters())
    t = table(
        f"{cfg.name}/{cfg.exp_name}: {cfg.model}, {cfg.finetune}, {n_train:,} of {n_all:,} parameters train",
        "robot",
        "embodiment",
        "train tuples",
        "val tuples",
        "share of batches",
    )
    for name, key, n, v, share in describe(data):
        t.add_row(name, key, str(n), str(v), f"{share:.1%}")
    console.print(t)
    console.print(
        f"batch {cfg.batch_size} = {micro} per process x {info.world_size} process(es) x {cfg.grad_accum} "
        f"accumulation; steps {start} -> {cfg.num_steps}; device {info.device}; run {run}"
    )


def _print_result(r: TrainResult) -> None:
    val = ", ".join(f"{k} {v:.4f}" for k, v in r.val.items()) or "-"
    console.print(
        f"done: {r.steps} steps in {r.seconds:.0f} s ({r.tuples_per_s:.0f} tuples/s); "
        f"train loss {r.final_loss:.4f}; val {val}; checkpoint {r.checkpoint}"
    )
