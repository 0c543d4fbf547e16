"""Named training presets: ``chorus train PRESET --exp-name NAME [--dotted.overrides ...]``.

Register your own without touching the library, in a module of yours::

    from chorus.training import TrainConfig, register_preset
    register_preset("my_team", TrainConfig(model="pi05_tiny", init="assets/pi05_tiny_base",
                                           data=DataConfig(path="data/my_team")), "my two arms")

and run it with ``CHORUS_PLUGINS=my_module chorus train my_team --exp-name first`` (or call
``chorus.commands.train.main([...])`` from your own script).
"""

from __future__ import annotations

import dataclasses
import importlib
import os
from pathlib import Path

from chorus.errors import ChorusError, did_you_mean
from chorus.models.lora import LoraSettings
from chorus.training.config import DataConfig, OptimConfig, TrainConfig

#: Where the tiny pretrained base lives (a checkpoint directory written by the `pretrain_tiny` preset).
TINY_BASE = "assets/pi05_tiny_base"
#: Where the real π0.5 base goes (openpi's or LeRobot's PyTorch export with paligemma_tokenizer.model).
PI05_BASE = "checkpoints/pi05_base"
#: The team tasks of the simulation benchmark, with the paper's per-robot sampling weights: uniform
#: over tuples for two robots whose rates differ by at most 2x; the three-robot team upweights the
#: Kinova 2x, since the two 30 Hz YAMs generate ~4x its tuples (§3.2).
THREE_ROBOT_WEIGHTS = {"kinova": 2.0}
TEAM_TASKS: dict[str, dict[str, float]] = {
    "basket_lift": {},
    "handover": {},
    "tape_measure": {},
    "three_robot_transport": THREE_ROBOT_WEIGHTS,
}

_PRESETS: dict[str, tuple[TrainConfig, str]] = {}
RESERVED = ("export", "list")


def register_preset(name: str, config: TrainConfig, description: str = "") -> None:
    """Add a named preset; names are unique."""
    if not name or not name.replace("_", "").replace("-", "").isalnum():
        raise ChorusError(f"preset names are letters, digits, '_' and '-', got '{name}'")
    if name in _PRESETS:
        raise ChorusError(f"training preset '{name}' is already registered")
    if name in RESERVED:
        raise ChorusError(f"'{name}' is a `chorus train` command, not a preset name")
    _PRESETS[name] = (dataclasses.replace(config, name=name), description)


def get_preset(name: str) -> TrainConfig:
    load_plugins()
    if name not in _PRESETS:
        raise ChorusError(f"unknown training preset '{name}'{did_you_mean(name, _PRESETS)}")
    return _PRESETS[name][0]


def list_presets() -> dict[str, tuple[TrainConfig, str]]:
    load_plugins()
    return dict(sorted(_PRESETS.items()))


_LOADED: set[str] = set()


def load_plugins() -> None:
    """Import the modules named in ``CHORUS_PLUGINS`` (comma-separated) so their presets register."""
    for mod in filter(None, (m.strip() for m in os.environ.get("CHORUS_PLUGINS", "").split(","))):
        if mod in _LOADED:
            continue
        try:
            importlib.import_module(mod)
        except ImportError as e:
            raise ChorusError(f"CHORUS_PLUGINS names '{mod}', which cannot be imported ({e})") from None
        _LOADED.add(mod)


# ------------------------------------------------------------------------------------------- the presets
register_preset(
    "debug",
    TrainConfig(
        model="pi05_dummy",
        finetune="full",
        data=DataConfig(synthetic=True, image_hw=(32, 32), num_workers=0, val_fraction=0.25),
        optim=OptimConfig(peak_lr=1e-3, warmup_steps=1, decay_steps=8, decay_lr=1e-4),
        batch_size=4,
        num_steps=4,
        log_every=1,
        save_every=2,
        val_every=2,
        val_batches=1,
    ),
    "a few steps of the dummy model on a small generated team (tests, smoke checks)",
)

# The stand-in for π0.5's pretraining: the tiny backbone from scratch on every embodiment's solo skills.
register_preset(
    "pretrain_tiny",
    TrainConfig(
        model="pi05_tiny",
        finetune="full",
        # Frames decoded once into memory; on a 2-core CPU collating them in-process beats worker
        # processes that compete with the trainer for the cores (benchmarks/train.py).
        data=DataConfig(
            path="outputs/data/pretrain", weighting="balanced", augment_shift=4, val_fraction=0.05, num_workers=0
        ),
        optim=OptimConfig(peak_lr=1e-3, warmup_steps=200, decay_steps=3000, decay_lr=1e-4, weight_decay=1e-4),
        batch_size=32,
        num_steps=3000,
        noise_draws=4,
        save_every=500,
        val_every=250,
        log_every=20,
    ),
    "pi05_tiny from scratch on the single-robot corpus (`chorus sim collect-pretrain`)",
)

_TINY_FINETUNE = TrainConfig(
    model="pi05_tiny",
    init=TINY_BASE,
    finetune="lora",
    lora=LoraSettings(),
    # 2e-3 (not 5e-4): at the CPU's few hundred steps, validation loss on basket_lift after 600 steps is
    # 0.069 instead of 0.095 (docs/training.md).
    optim=OptimConfig(peak_lr=2e-3, warmup_steps=100, decay_steps=2000, decay_lr=2e-4, weight_decay=1e-10),
    batch_size=32,
    num_steps=2000,
    noise_draws=4,
    save_every=500,
    val_every=250,
    log_every=20,
)
_PI05_FINETUNE = TrainConfig(
    model="pi05",
    init=PI05_BASE,
    finetune="lora",
    lora=LoraSettings(vlm_rank=16, vlm_alpha=16.0, expert_rank=32, expert_alpha=32.0),
    optim=OptimConfig(),  # AdamW b1 0.9, b2 0.95, wd 1e-10, clip 1, warmup 1000 -> 2.5e-5, cosine to 2.5e-6 / 30k
    batch_size=64,
    num_steps=20_000,
    precision="auto",
    activation_checkpointing=True,  # batch 64 of the 3.35 B model fits one card only this way (docs/training.md)
    gpu_memory="auto",  # micro-batch x accumulation from the card's memory; the effective batch stays 64
    save_every=1000,
    val_every=1000,
    log_every=50,
)
#: Base odometry targets are trained as offsets from the measured base pose: absolute targets are bimodal
#: over a carry (0 m before, 1.8 m after) and a small model regresses to their middle, driving off before
#: grasping. Arm targets stay absolute, as in the tiny base's pretraining.
SIM_DELTA_GROUPS = ("base",)
#: three_robot_transport: only the YAMs' bases as offsets. The Kinova's base goes 0 -> +0.1 m (the push) ->
#: 0 -> 0.63 m aside, and as offsets it drove on at the push's speed past anything in its data (+1.7 m,
#: through the doorway, in the revision 2 model): once its odometry leaves the data's range its state
#: saturates and no offset says "stop". Its absolute targets stay inside the range it was shown.
TASK_DELTA_GROUPS = {"three_robot_transport": ("yam/mobile:base",)}
for _task, _weights in TEAM_TASKS.items():
    _data = DataConfig(
        path=f"outputs/data/{_task}",
        robot_weights=dict(_weights),
        augment_shift=4,
        num_workers=0,
        delta_groups=TASK_DELTA_GROUPS.get(_task, SIM_DELTA_GROUPS),
    )
    register_preset(
        _task,
        dataclasses.replace(_TINY_FINETUNE, data=_data),
        f"LoRA on the pretrained tiny base, {_task} team (`chorus sim collect {_task}`)",
    )
    register_preset(
        f"pi05_{_task}",
        dataclasses.replace(_PI05_FINETUNE, data=dataclasses.replace(_data, augment_shift=0, num_workers=4)),
        f"the paper's recipe on π0.5 (GPU), {_task} team",
    )


def shortened_finetune(
    task: str,
    *,
    data: str | Path,
    runs_dir: str | Path,
    exp_name: str,
    steps: int,
    init: str | Path = TINY_BASE,
    seed: int = 0,
    robots: tuple[str, ...] = (),
) -> TrainConfig:
    """The task's tiny LoRA preset cut to ``steps`` (warmup and cosine scaled with it), on ``data``: what the
    demo and the experiment harness train. ``robots`` restricts training to those robots (a policy per robot).
    The model is the base's own (``base_model``): a base pretrained with another tower finetunes as it is."""
    cfg = get_preset(task)
    warmup = min(cfg.optim.warmup_steps, max(1, steps // 10))
    return dataclasses.replace(
        cfg,
        model=base_model(init, cfg.model),
        exp_name=exp_name,
        runs_dir=str(runs_dir),
        init=str(init),
        num_steps=steps,
        save_every=max(1, steps // 4),  # a stopped run continues from its last quarter (train_to_completion)
        val_every=max(1, steps // 3),
        seed=seed,
        optim=dataclasses.replace(cfg.optim, warmup_steps=warmup, decay_steps=steps),
        data=dataclasses.replace(cfg.data, path=str(data), robots=robots),
    )


def base_model(init: str | Path, default: str) -> str:
    """The registered model config the weights at ``init`` were built with; ``default`` where there are no
    weights there yet (the trainer then says so) or they are ``default``'s. Weights of an architecture no
    config describes are a one-line error naming their tower."""
    from chorus.checkpoint import weights_config
    from chorus.models.config import config_name_of, get_model_config, same_architecture

    if not Path(init).exists():
        return default
    config = weights_config(init)
    if same_architecture(config, get_model_config(default)):
        return default
    name = config_name_of(config)
    if name is None:
        raise ChorusError(
            f"{init}: its model (vision {config.vision.image_size} px / {config.vision.patch_size} px"
            f"{', stem ' + str(list(config.vision.stem)) if config.vision.stem else ''}) matches no registered"
            " model config (register one from a CHORUS_PLUGINS module)"
        )
    return name
