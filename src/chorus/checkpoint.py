"""Reading checkpoints, below everything that serves or trains: which directory is a checkpoint, the
robots a policy was trained on (``robots.json``) and their stats, and the trained model itself.

``chorus train`` writes the checkpoints (``chorus.training.checkpoints``, which has the layout); the
policy, the server, the model commands and the baselines read them through this module only, so the
serving path never imports the trainer.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file
from torch import nn

from chorus.data.stats import NORM_STATS_NAME, RobotStats, load_stats
from chorus.embodiments import EmbodimentSpec
from chorus.errors import ChorusError
from chorus.models.config import Pi05Config
from chorus.transforms import MIN_SCALE

CHECKPOINTS = "checkpoints"
COMPLETE = "COMPLETE"
ROBOTS_FILE = "robots.json"
TRAIN_CONFIG = "train_config.json"
STATE = "training_state"


def list_checkpoints(run: str | Path) -> list[Path]:
    """Complete checkpoints of a run, oldest first."""
    root = Path(run) / CHECKPOINTS
    if not root.is_dir():
        return []
    steps = [p for p in root.iterdir() if p.name.isdigit() and (p / COMPLETE).is_file()]
    return sorted(steps, key=lambda p: int(p.name))


def resolve_checkpoint(path: str | Path) -> Path:
    """A checkpoint directory, or the newest complete checkpoint of a run directory."""
    p = Path(path)
    if (p / COMPLETE).is_file():
        return p
    if p.name == CHECKPOINTS:
        p = p.parent
    found = list_checkpoints(p)
    if found:
        return found[-1]
    if (p / TRAIN_CONFIG).is_file():
        raise ChorusError(f"{p}: checkpoint is incomplete (no {COMPLETE} marker; the save was interrupted)")
    raise ChorusError(f"{p}: not a checkpoint or a run directory with checkpoints")


def is_checkpoint(path: str | Path) -> bool:
    p = Path(path)
    return (p / COMPLETE).is_file() or bool(list_checkpoints(p if p.name != CHECKPOINTS else p.parent))


@dataclass(frozen=True)
class RobotCard:
    """What serving needs to know of one robot the policy was trained on."""

    name: str
    spec: EmbodimentSpec
    role: str
    identity: str  # embodiment token + role
    task: str  # the team's task text ("" for a corpus: every query brings its own)

    @property
    def prompt(self) -> str:
        from chorus.data.team import team_prompt

        return team_prompt(self.identity, self.task)

    def to_json(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "spec": self.spec.to_json(),
            "role": self.role,
            "identity": self.identity,
            "task": self.task,
        }

    @classmethod
    def from_json(cls, obj: dict[str, Any]) -> RobotCard:
        return cls(obj["name"], EmbodimentSpec.from_json(obj["spec"]), obj["role"], obj["identity"], obj["task"])


@dataclass(frozen=True)
class PolicyMeta:
    """robots.json: the robots, and how their inputs were shaped in training."""

    robots: tuple[RobotCard, ...]
    slots: tuple[str, ...]
    image_hw: tuple[int, int]
    norm_mode: str
    source: str  # "team" or "corpus"
    team: str
    delta_groups: tuple[str, ...] = ()  # action groups predicted relative to the state (stats are of deltas)
    min_spread: float = MIN_SCALE  # checkpoints written before it was recorded were all trained with the default
    blind: bool = False  # trained with no camera (every image slot absent); served the same way

    def to_json(self) -> dict[str, Any]:
        return {
            "format": "chorus.policy/v1",
            "robots": [r.to_json() for r in self.robots],
            "slots": list(self.slots),
            "image_hw": list(self.image_hw),
            "norm_mode": self.norm_mode,
            "source": self.source,
            "team": self.team,
            "delta_groups": list(self.delta_groups),
            "min_spread": self.min_spread,
            "blind": self.blind,
        }

    @classmethod
    def from_json(cls, obj: dict[str, Any]) -> PolicyMeta:
        return cls(
            tuple(RobotCard.from_json(r) for r in obj["robots"]),
            tuple(obj["slots"]),
            (int(obj["image_hw"][0]), int(obj["image_hw"][1])),
            obj["norm_mode"],
            obj["source"],
            obj["team"],
            tuple(obj.get("delta_groups", ())),
            float(obj.get("min_spread", MIN_SCALE)),
            bool(obj.get("blind", False)),
        )


# ---------------------------------------------------------------------------------------------- reading
def load_tensors(path: Path) -> dict[str, torch.Tensor]:
    if not path.is_file():
        raise ChorusError(f"{path}: missing; the checkpoint is incomplete or corrupt")
    try:
        return load_file(str(path))
    except (SafetensorError, OSError, ValueError) as e:
        raise ChorusError(f"{path}: corrupt ({e})") from None


def load_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise ChorusError(f"{path}: missing; the checkpoint is incomplete or corrupt") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ChorusError(f"{path}: corrupt ({e})") from None


def read_model_config(ckpt: Path) -> tuple[str, Pi05Config]:
    """-> (how it was finetuned: "lora" or "full", the model's configuration), from train_config.json."""
    obj = load_json(ckpt / TRAIN_CONFIG)
    mc, finetune = obj.get("model_config"), obj.get("finetune", "full")
    if mc is None:
        raise ChorusError(f"{ckpt / TRAIN_CONFIG}: no model_config")
    if finetune not in ("lora", "full"):
        raise ChorusError(f"{ckpt / TRAIN_CONFIG}: finetune is {finetune!r}, not 'lora' or 'full'")
    return finetune, Pi05Config.from_dict(mc)


def read_meta(ckpt: Path) -> tuple[PolicyMeta, dict[str, RobotStats]]:
    try:
        meta = PolicyMeta.from_json(load_json(ckpt / ROBOTS_FILE))
    except (KeyError, TypeError, ValueError) as e:
        raise ChorusError(f"{ckpt / ROBOTS_FILE}: malformed ({e})") from None
    return meta, load_stats(ckpt / NORM_STATS_NAME)


def export_checkpoint(src: str | Path, out: str | Path) -> Path:
    """Copy what serving needs (everything but ``training_state/``) into a new directory: a checkpoint
    to share, commit or deploy, which ``load_policy_model`` and ``--init`` accept like the original."""
    from chorus.errors import require_new_dir

    ckpt, out = resolve_checkpoint(src), Path(out)
    require_new_dir(out)
    shutil.copytree(ckpt, out, ignore=shutil.ignore_patterns(STATE), dirs_exist_ok=True)
    return out


def load_policy_model(path: str | Path, *, device: str = "cpu", use_ema: bool = True) -> tuple[nn.Module, Path]:
    """The trained model of a checkpoint (or a run's newest), ready to sample: adapters merged, EMA
    weights in place when present. -> (Pi05Model in eval mode, checkpoint directory)."""
    from chorus.models.lora import load_adapter, merge
    from chorus.models.weights import load_pretrained

    ckpt = resolve_checkpoint(path)
    finetune, model_config = read_model_config(ckpt)
    if finetune == "lora":
        base, _ = load_pretrained(ckpt / "base", config=model_config, device=device)
        try:
            model = load_adapter(base, ckpt / "adapter")
        except (ValueError, RuntimeError, OSError, SafetensorError) as e:
            raise ChorusError(f"{ckpt / 'adapter'}: cannot load the adapter ({e})") from None
    else:
        model, _ = load_pretrained(ckpt / "model", config=model_config, device=device)
    if use_ema and (ckpt / "ema.safetensors").is_file():
        ema = load_tensors(ckpt / "ema.safetensors")
        params = dict(model.named_parameters())
        unknown = [k for k in ema if k not in params]
        if unknown:
            raise ChorusError(f"{ckpt / 'ema.safetensors'}: names {unknown[:2]} are not the model's")
        with torch.no_grad():
            for k, v in ema.items():
                params[k].copy_(v)
    if finetune == "lora":
        model = merge(model)
    return model.eval(), ckpt


def weights_config(path: str | Path) -> Pi05Config:
    """The model configuration of what ``load_weights`` would load, read from its JSON and headers only."""
    from chorus.models.weights import read_config

    if is_checkpoint(path):
        return read_model_config(resolve_checkpoint(path))[1]
    return read_config(path)


def load_weights(path: str | Path, *, device: str = "cpu") -> tuple[nn.Module, Path]:
    """A ``chorus train`` checkpoint's trained model (as ``load_policy_model``) or a weights directory in
    any layout (as ``load_pretrained``) -> (Pi05Model in eval mode, the directory its files came from)."""
    from chorus.models.weights import load_pretrained

    if is_checkpoint(path):
        return load_policy_model(path, device=device)
    model, _ = load_pretrained(path, device=device)
    return model.eval(), Path(path)
