"""Training configuration: frozen dataclasses, resolved once, saved into every checkpoint as JSON.

``batch_size`` is the effective batch of one optimizer step, whatever the hardware: each of the
``world_size`` processes takes ``batch_size / (world_size * grad_accum)`` tuples per micro-step.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from typing import Any, Literal, get_args

from chorus.embodiments import is_registered, list_embodiments
from chorus.embodiments.spec import DimGroup
from chorus.errors import ChorusError
from chorus.models.lora import LoraSettings
from chorus.transforms import MIN_SCALE, NormMode, split_delta_group

Finetune = Literal["full", "lora"]
Precision = Literal["auto", "float32", "bfloat16"]
Strategy = Literal["ddp", "fsdp"]


@dataclass(frozen=True)
class DataConfig:
    """Where tuples come from and how they are cut."""

    path: str = ""  # a team (team.json) or single-robot corpus (corpus.json) directory
    synthetic: bool = False  # generate a small toy team inside the run directory instead (debug)
    image_hw: tuple[int, int] | None = None  # every camera resized to this; None: the largest camera
    norm_mode: NormMode = "quantile"
    #: dims whose q01..q99 half-range (or std) is below this, in the data's own units (m, rad), are only
    #: shifted, not scaled; recorded in the checkpoint so serving unnormalises as training normalised
    min_spread: float = MIN_SCALE
    #: action dim groups trained as offsets from the current state ("base", "ee_pos", ...; openpi's
    #: DeltaActions); the policy adds the query's state back, so robots still receive absolute targets
    delta_groups: tuple[str, ...] = ()
    weighting: Literal["uniform", "balanced"] = "uniform"  # per-tuple, or every robot equally often
    robot_weights: dict[str, float] = field(default_factory=dict)  # multiply a robot's tuples (Kinova x2)
    robots: tuple[str, ...] = ()  # train on these robots' tuples only (a policy per robot); () = every robot
    val_fraction: float = 0.1  # whole episodes held out for the per-robot validation loss
    frame_source: Literal["video", "memory"] = "memory"  # decode every episode once, or per tuple
    num_workers: int = 2  # DataLoader worker processes
    augment_shift: int = 0  # random-shift image augmentation, in pixels (0: off)
    #: each training tuple's state is left out of its prompt with this probability (the prompt then reads
    #: "State: ;"), so the policy cannot time every step from its own state alone; never at serving
    state_dropout: float = 0.0
    #: Gaussian noise of this std, in normalised units (the ~[-1, 1] range the model sees), added to every
    #: real state dim of each training tuple, so that a difference of a few state bins (a wrist's tracking
    #: error against a demonstrator's exactly held pose) cannot mark a task's phase; never at serving
    state_noise: float = 0.0
    #: tuples that start in the first ``early_s`` seconds of their episode are drawn this many times as
    #: often as the robot's other tuples (the robots' shares unchanged): the frames before a robot has
    #: moved are the only ones whose plan its own state cannot tell, and they are a few percent of a corpus
    early_weight: float = 1.0
    early_s: float = 1.0  # how long "early" lasts, s (only with early_weight != 1)
    #: train (and serve) with no camera at all: every image slot absent (the "without images" ablation);
    #: recorded in the checkpoint, so the served policy is as blind as it was trained
    blind: bool = False


@dataclass(frozen=True)
class OptimConfig:
    """AdamW with linear warmup and cosine decay (the paper's Appendix A table by default)."""

    peak_lr: float = 2.5e-5
    warmup_steps: int = 1000
    decay_steps: int = 30_000
    decay_lr: float = 2.5e-6
    b1: float = 0.9
    b2: float = 0.95
    eps: float = 1e-8
    weight_decay: float = 1e-10
    clip_grad_norm: float = 1.0  # 0: no clipping


@dataclass(frozen=True)
class TrainConfig:
    """One training run. Presets fill this in; the command line overrides any field by its dotted name."""

    name: str = ""  # the preset's name (runs go to <runs_dir>/<name>/<exp_name>)
    exp_name: str = ""  # this run's name
    model: str = "pi05_tiny"  # a registered model config (`chorus model configs`)
    init: str | None = None  # start from: a checkpoint or run directory, or pretrained weights; None: random
    finetune: Finetune = "lora"  # LoRA adapters on a frozen base, or every weight
    lora: LoraSettings = field(default_factory=LoraSettings)
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    batch_size: int = 64  # effective tuples per optimizer step (all processes, all accumulation steps)
    grad_accum: int = 1  # micro-steps per optimizer step
    num_steps: int = 20_000
    noise_draws: int = 1  # flow-matching (noise, time) draws per tuple, reusing one prefix encoding
    #: weight of the image read-out: each camera's mean image token, through one fixed random matrix, must
    #: give the robot's look target (observation.environment_state, normalised; `chorus sim collect`
    #: records it). Training only: nothing is added to the model or sent by a robot (docs/training.md).
    look_weight: float = 0.0
    #: what the read-out reads: "mean" (each camera's mean token) or "tokens" (every token, each through
    #: its own columns, so where in the image a token lies can carry where the target is)
    look_pool: Literal["mean", "tokens"] = "mean"
    precision: Precision = "auto"  # auto: bf16 autocast on GPUs that support it, float32 on a CPU
    #: keep only each transformer layer's input for backward and recompute the layer (same gradients,
    #: a fraction of the activation memory, ~1/3 more compute; `chorus model memory` shows what fits)
    activation_checkpointing: bool = False
    #: fit the micro-batch to a card: "auto" (the CUDA device's memory), an amount ("24GB"), or "" (use
    #: grad_accum as given). The effective batch_size stays; grad_accum becomes what the memory plan fits
    #: (`chorus model memory`), resolved at each start and printed with the run's plan.
    gpu_memory: str = ""
    ema_decay: float | None = None  # keep an exponential moving average of the trained weights
    seed: int = 0
    device: str = "auto"  # auto: cuda when available, else cpu
    strategy: Strategy = "ddp"  # under torchrun: data parallel, or sharded (full finetuning only)
    log_every: int = 10
    save_every: int = 1000
    keep_checkpoints: int = 3  # keep the newest k checkpoints (0: all)
    val_every: int = 500  # 0: no validation
    val_batches: int = 2  # fixed validation batches per robot
    runs_dir: str = "runs"
    wandb: bool = False  # also log to Weights & Biases (needs the wandb package)
    overwrite: bool = False  # replace an existing run directory
    resume: bool = False  # continue from the run directory's last checkpoint

    def to_json(self) -> dict[str, Any]:
        return {"format": "chorus.train/v1", **dataclasses.asdict(self)}

    def dumps(self) -> str:
        return json.dumps(self.to_json(), indent=2)

    @classmethod
    def from_json(cls, obj: dict[str, Any]) -> TrainConfig:
        d = _tuples({k: v for k, v in obj.items() if k != "format"})
        try:
            d["lora"] = LoraSettings(**_tuples(d.get("lora", {})))
            d["data"] = DataConfig(**_tuples(d.get("data", {})))
            d["optim"] = OptimConfig(**_tuples(d.get("optim", {})))
            return cls(**d)
        except TypeError as e:
            raise ChorusError(f"malformed training config: {e}") from None

    def replace(self, **changes: Any) -> TrainConfig:
        return dataclasses.replace(self, **changes)


def _tuples(fields: dict[str, Any]) -> dict[str, Any]:
    """JSON lists back to the tuples the configs declare, so a config read back equals the one written."""

    def tup(v: Any) -> Any:
        return tuple(tup(x) for x in v) if isinstance(v, list) else v

    return {k: tup(v) for k, v in fields.items()}


def micro_batch(config: TrainConfig, world_size: int) -> int:
    """Tuples one process takes per micro-step; the effective batch must split evenly."""
    parts = world_size * config.grad_accum
    if config.batch_size < 1 or config.grad_accum < 1:
        raise ChorusError("batch_size and grad_accum must be at least 1")
    if config.batch_size % parts:
        raise ChorusError(
            f"batch_size {config.batch_size} does not split over {world_size} process(es) x "
            f"{config.grad_accum} accumulation step(s); choose a multiple of {parts}"
        )
    return config.batch_size // parts


def check_config(config: TrainConfig) -> None:
    """Problems a user can fix on the command line, as one-line errors."""
    if not config.exp_name:
        raise ChorusError("give the run a name: --exp-name NAME")
    if "/" in config.exp_name or config.exp_name.startswith("."):
        raise ChorusError(f"--exp-name must be a plain name, got '{config.exp_name}'")
    if config.num_steps < 1:
        raise ChorusError("num_steps must be at least 1")
    if config.noise_draws < 1:
        raise ChorusError("noise_draws must be at least 1")
    if not config.data.synthetic and not config.data.path:
        raise ChorusError("no training data: set --data.path to a team or corpus directory")
    if not 0.0 <= config.data.val_fraction < 1.0:
        raise ChorusError("data.val_fraction must be in [0, 1)")
    if not 0.0 <= config.data.state_dropout < 1.0:
        raise ChorusError(f"--data.state-dropout must be in [0, 1), got {config.data.state_dropout}")
    if not 0.0 <= config.data.state_noise < 1.0:
        raise ChorusError(f"--data.state-noise must be in [0, 1) (normalised units), got {config.data.state_noise}")
    if not (config.data.early_weight > 0 and math.isfinite(config.data.early_weight)):
        raise ChorusError(f"--data.early-weight must be a finite number > 0 (1: off), got {config.data.early_weight}")
    if not config.data.early_s > 0:
        raise ChorusError(f"--data.early-s must be > 0 seconds, got {config.data.early_s}")
    if not config.data.min_spread > 0:
        raise ChorusError(f"--data.min-spread must be > 0 (data units; default 1e-4), got {config.data.min_spread}")
    if not config.look_weight >= 0:
        raise ChorusError(f"--look-weight must be >= 0 (0: no image read-out), got {config.look_weight}")
    if config.ema_decay is not None and not 0.0 < config.ema_decay < 1.0:
        raise ChorusError("ema_decay must be in (0, 1)")
    if config.overwrite and config.resume:
        raise ChorusError("--overwrite and --resume exclude each other")
    if config.strategy == "fsdp" and config.finetune == "lora":
        raise ChorusError("strategy fsdp shards full finetuning; LoRA runs use ddp (the adapters are small)")
    if config.strategy == "fsdp" and config.ema_decay is not None:
        raise ChorusError("EMA is not kept under strategy fsdp; drop --ema-decay or use ddp")
    groups = set(get_args(DimGroup))
    split = {g: split_delta_group(g) for g in config.data.delta_groups}
    unknown = [g for g, (_, group) in split.items() if group not in groups]
    if unknown:
        raise ChorusError(
            f"data.delta_groups {unknown} are not dim groups (choose from {sorted(groups)}, optionally "
            "prefixed by an embodiment: 'yam/mobile:base')"
        )
    unregistered = [g for g, (key, _) in split.items() if key and not is_registered(key)]
    if unregistered:
        keys = [e.key for e in list_embodiments()]
        raise ChorusError(
            f"data.delta_groups {unregistered} name embodiments that are not registered (choose from {keys})"
        )
    micro_batch(config, 1)
