"""Checkpoint layouts: ours, openpi's PyTorch π0.5 and LeRobot's ``pi05``; loading, saving, inspecting.

Every layout holds one ``model.safetensors`` (never a pickle) and a ``config.json``. Our parameter
names map onto openpi's by prefix; LeRobot's are openpi's under ``model.``:

=========================  =====================================================================
ours                       openpi (LeRobot: the same under ``model.``)
=========================  =====================================================================
``vision.*``               ``paligemma_with_expert.paligemma.model.vision_tower.vision_model.*``
``vision_proj.*``          ``paligemma_with_expert.paligemma.model.multi_modal_projector.linear.*``
``vlm.*``                  ``paligemma_with_expert.paligemma.model.language_model.*``
``expert.*``               ``paligemma_with_expert.gemma_expert.model.*``
``action_in_proj.*`` …     the same (``action_out_proj``, ``time_mlp_in``, ``time_mlp_out``)
=========================  =====================================================================

PaliGemma's ``lm_head`` shares the token embedding (safetensors keeps one name of a tied pair), so it
stands in for a missing ``embed_tokens``; the expert's unused ``lm_head`` is ignored.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import torch
from safetensors import safe_open
from safetensors.torch import save_file

from chorus.errors import ChorusError
from chorus.models.config import (
    PALIGEMMA_VOCAB_SIZE,
    GemmaConfig,
    Pi05Config,
    VisionConfig,
    gemma_variant,
)
from chorus.models.pi05.model import Pi05Model

Layout = Literal["chorus", "openpi", "lerobot"]
WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
CHORUS_FORMAT = "chorus.pi05/v1"
META_KEY = "chorus.config"  # safetensors header entry holding our full config JSON

_PG = "paligemma_with_expert.paligemma."
OPENPI_PREFIXES: tuple[tuple[str, str], ...] = (
    ("vision_proj.", _PG + "model.multi_modal_projector.linear."),
    ("vision.", _PG + "model.vision_tower.vision_model."),
    ("vlm.", _PG + "model.language_model."),
    ("expert.", "paligemma_with_expert.gemma_expert.model."),
    ("action_in_proj.", "action_in_proj."),
    ("action_out_proj.", "action_out_proj."),
    ("time_mlp_in.", "time_mlp_in."),
    ("time_mlp_out.", "time_mlp_out."),
)
LM_HEAD = _PG + "lm_head.weight"
IGNORED = (LM_HEAD, "paligemma_with_expert.gemma_expert.lm_head.weight")
_PI0_ONLY = ("state_proj.", "action_time_mlp_in.", "action_time_mlp_out.")


def _outer(layout: Layout) -> str:
    return "model." if layout == "lerobot" else ""


def to_layout(key: str, layout: Layout) -> str:
    """Our parameter name -> its name in ``layout``."""
    if layout == "chorus":
        return key
    for ours, theirs in OPENPI_PREFIXES:
        if key.startswith(ours):
            return _outer(layout) + theirs + key[len(ours) :]
    raise KeyError(key)


def from_layout(key: str, layout: Layout) -> str | None:
    """A name in ``layout`` -> ours, or None when it is not one of our parameters."""
    if layout == "chorus":
        return key
    outer = _outer(layout)
    if not key.startswith(outer):
        return None
    key = key[len(outer) :]
    for ours, theirs in OPENPI_PREFIXES:
        if key.startswith(theirs):
            return ours + key[len(theirs) :]
    return None


def detect_layout(keys: list[str]) -> Layout:
    if any(k.startswith("model.paligemma_with_expert.") for k in keys):
        return "lerobot"
    if any(k.startswith("paligemma_with_expert.") for k in keys):
        return "openpi"
    if any(k.startswith(("vlm.", "expert.")) for k in keys):
        return "chorus"
    raise ChorusError("no π0.5 parameters found (expected openpi, LeRobot or CHORUS names)")


# ------------------------------------------------------------------------------------------------ config
def _count_layers(shapes: dict[str, tuple[int, ...]], prefix: str) -> int:
    pat = re.compile(re.escape(prefix) + r"(\d+)\.")
    found = {int(m.group(1)) for k in shapes if (m := pat.match(k))}
    return max(found) + 1 if found else 0


def _need(shapes: dict[str, tuple[int, ...]], key: str) -> tuple[int, ...]:
    if key not in shapes:
        raise ChorusError(f"checkpoint has no '{key}', which the configuration is read from")
    return shapes[key]


def gemma_from_shapes(shapes: dict[str, tuple[int, ...]], prefix: str, num_heads: int | None = None) -> GemmaConfig:
    """A stream's widths from its weights; kv heads are taken as 1 (all π0.5 Gemmas are multi-query)."""
    q = _need(shapes, f"{prefix}layers.0.self_attn.q_proj.weight")
    k = _need(shapes, f"{prefix}layers.0.self_attn.k_proj.weight")
    head_dim = k[0]
    return GemmaConfig(
        width=q[1],
        depth=_count_layers(shapes, f"{prefix}layers."),
        mlp_dim=_need(shapes, f"{prefix}layers.0.mlp.gate_proj.weight")[0],
        num_heads=num_heads or q[0] // head_dim,
        num_kv_heads=1,
        head_dim=head_dim,
    )


def vision_from_shapes(shapes: dict[str, tuple[int, ...]], num_heads: int | None = None) -> VisionConfig:
    """The vision tower's sizes from its weights. Heads are not stored: 16 for So400m (width 1152), else
    one per 64 channels, unless given."""
    patch = _need(shapes, "vision.embeddings.patch_embedding.weight")
    n_stem = _count_layers(shapes, "vision.embeddings.stem.")  # 0 for SigLIP's own towers
    stem = tuple(shapes[f"vision.embeddings.stem.{i}.weight"][0] for i in range(n_stem))
    width, p = patch[0], patch[2] * 2 ** len(stem)
    n = _need(shapes, "vision.embeddings.position_embedding.weight")[0]
    side = math.isqrt(n)
    return VisionConfig(
        image_size=side * p,
        patch_size=p,
        stem=stem,
        width=width,
        depth=_count_layers(shapes, "vision.encoder.layers."),
        mlp_dim=_need(shapes, "vision.encoder.layers.0.mlp.fc1.weight")[0],
        num_heads=num_heads or (16 if width == 1152 else max(1, width // 64)),
    )


def infer_config(shapes: dict[str, tuple[int, ...]], meta: dict[str, Any]) -> Pi05Config:
    """Build the configuration from ``config.json`` (ours, openpi's or LeRobot's) and the weights' shapes."""
    if meta.get("format") == CHORUS_FORMAT:
        return Pi05Config.from_dict({k: v for k, v in meta.items() if k != "format"})
    vocab = _need(shapes, "vlm.embed_tokens.weight")[0]
    names: dict[str, str] = {}
    if "paligemma_variant" in meta:  # openpi's and LeRobot's config.json name the Gemma variants
        vlm, expert = gemma_variant(meta["paligemma_variant"]), gemma_variant(meta["action_expert_variant"])
        names = {"vlm": meta["paligemma_variant"], "expert": meta["action_expert_variant"]}
    else:
        vlm = gemma_from_shapes(shapes, "vlm.")
        expert = gemma_from_shapes(shapes, "expert.", num_heads=vlm.num_heads)
    action_dim = _need(shapes, "action_in_proj.weight")[1]
    horizon = meta.get("action_horizon", meta.get("chunk_size", 50))
    max_len = meta.get("tokenizer_max_length", meta.get("max_token_len", 200))
    return Pi05Config(
        vlm=vlm,
        expert=expert,
        vision=vision_from_shapes(shapes),
        action_dim=action_dim,
        action_horizon=int(horizon),
        max_token_len=int(max_len),
        tokenizer="paligemma" if vocab == PALIGEMMA_VOCAB_SIZE else "offline",
        vocab_size=vocab,
        names=names,
    )


# ------------------------------------------------------------------------------------------------ loading
@dataclass
class LoadReport:
    """What loading found: the layout, our keys that had no tensor, and names we did not use."""

    layout: Layout
    config: Pi05Config
    missing: list[str] = field(default_factory=list)  # our parameter names absent from the file
    unexpected: list[str] = field(default_factory=list)  # file names that are not parameters of ours
    ignored: list[str] = field(default_factory=list)  # known, unused names (lm_head)
    notes: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.missing and not self.unexpected


def _read_meta(path: Path) -> dict[str, Any]:
    cfg = path / CONFIG_FILE
    if not cfg.is_file():
        return {}
    try:
        meta = json.loads(cfg.read_text())
    except json.JSONDecodeError as e:
        raise ChorusError(f"{cfg}: not valid JSON ({e})") from None
    return meta if isinstance(meta, dict) else {}


def _weights_file(path: Path) -> Path:
    path = Path(path)
    if path.is_file() and path.suffix == ".safetensors":
        return path
    if not path.is_dir():
        raise ChorusError(f"{path}: no such checkpoint directory")
    f = path / WEIGHTS_FILE
    if not f.is_file():
        pickles = [p.name for p in path.iterdir() if p.suffix in {".pt", ".pth", ".bin", ".ckpt", ".pkl"}]
        hint = f" ({', '.join(pickles)} are pickles, which CHORUS never loads)" if pickles else ""
        raise ChorusError(f"{path}: no {WEIGHTS_FILE}{hint}")
    return f


@dataclass(frozen=True)
class FileIndex:
    """A safetensors file's header, read once: names, shapes, and how they map onto our parameters."""

    path: Path
    layout: Layout
    keys: list[str]  # every tensor name in the file
    shapes: dict[str, tuple[int, ...]]  # our name -> shape
    names: dict[str, str]  # our name -> the file's name for it
    header: dict[str, str]  # safetensors metadata


def index_file(path: str | Path) -> FileIndex:
    """Read a checkpoint's header (no tensor data)."""
    f = _weights_file(Path(path))
    try:
        with safe_open(str(f), framework="pt") as sf:
            keys = list(sf.keys())
            raw_shapes = {k: tuple(sf.get_slice(k).get_shape()) for k in keys}
            header = sf.metadata() or {}
    except Exception as e:  # safetensors raises its own error types for truncated/corrupt headers
        raise ChorusError(f"{f}: cannot read safetensors ({e})") from None
    layout = detect_layout(keys)
    shapes, names = {}, {}
    for k in keys:
        ours = from_layout(k, layout)
        if ours is not None:
            shapes[ours], names[ours] = raw_shapes[k], k
    lm_head = _outer(layout) + LM_HEAD
    if "vlm.embed_tokens.weight" not in shapes and lm_head in raw_shapes:
        shapes["vlm.embed_tokens.weight"], names["vlm.embed_tokens.weight"] = raw_shapes[lm_head], lm_head
    return FileIndex(f, layout, keys, shapes, names, header)


def _config_of(idx: FileIndex) -> Pi05Config:
    """The configuration of indexed weights: their ``config.json`` (or header metadata) and shapes."""
    meta = _read_meta(idx.path.parent)
    if meta.get("format") != CHORUS_FORMAT and META_KEY in idx.header:
        try:
            meta = json.loads(idx.header[META_KEY])
        except json.JSONDecodeError:
            raise ChorusError(f"{idx.path}: header entry '{META_KEY}' is not valid JSON") from None
    return infer_config(idx.shapes, meta)


def read_config(path: str | Path) -> Pi05Config:
    """A weights directory's model configuration, from its header and ``config.json`` (no tensor read)."""
    return _config_of(index_file(path))


def load_pretrained(
    path: str | Path, *, config: Pi05Config | None = None, strict: bool = True, device: str = "cpu"
) -> tuple[Pi05Model, LoadReport]:
    """Load a π0.5 checkpoint directory in any of the three layouts.

    ``strict``: any missing parameter or unexpected name is an error (listing the first few). Shapes are
    always checked; the first mismatching name is reported with both shapes.
    """
    idx = index_file(path)
    f, layout, file_keys, shapes, names = idx.path, idx.layout, idx.keys, idx.shapes, idx.names
    outer = _outer(layout)
    pi0 = [k for k in file_keys if k[len(outer) :].startswith(_PI0_ONLY)]
    if pi0:
        raise ChorusError(f"{f}: '{pi0[0]}' belongs to π0, not π0.5 (this loader reads π0.5 checkpoints)")
    if config is None:
        config = _config_of(idx)
    with torch.device("meta"):  # shapes only: a 3B model is not randomly initialised just to be overwritten
        own = Pi05Model(config).state_dict()
    report = LoadReport(layout=layout, config=config)
    used = set(names.values())
    report.ignored = [k for k in file_keys if k[len(outer) :] in IGNORED and k not in used]
    report.unexpected = [k for k in file_keys if k not in used and k not in report.ignored]
    report.missing = [k for k in own if k not in shapes]
    if names.get("vlm.embed_tokens.weight", "").endswith("lm_head.weight"):
        report.notes.append("token embedding read from the tied lm_head.weight")
    for k, shape in shapes.items():
        if k in own and tuple(own[k].shape) != shape:
            raise ChorusError(
                f"{f}: '{names[k]}' has shape {list(shape)}, the configuration needs {list(own[k].shape)}"
            )
    if strict and not report.ok:
        parts = []
        if report.missing:
            parts.append(f"missing {len(report.missing)} (first: {to_layout(report.missing[0], layout)})")
        if report.unexpected:
            parts.append(f"unexpected {len(report.unexpected)} (first: {report.unexpected[0]})")
        raise ChorusError(f"{f}: checkpoint does not fit the model: {'; '.join(parts)}")
    if report.missing:  # non-strict: parameters the file lacks keep a fresh initialisation
        model = Pi05Model(config).to(device)
    else:
        with torch.device("meta"):
            model = Pi05Model(config)
        model.to_empty(device=device)
    params = model.state_dict()
    with safe_open(str(f), framework="pt", device=device) as sf, torch.no_grad():
        for k, name in names.items():
            if k in params:
                params[k].copy_(sf.get_tensor(name))
    return model, report


# ------------------------------------------------------------------------------------------------ saving
def layout_state_dict(model: Pi05Model, layout: Layout) -> dict[str, torch.Tensor]:
    return {to_layout(k, layout): v.detach().contiguous() for k, v in model.state_dict().items()}


def layout_meta(config: Pi05Config, layout: Layout) -> dict[str, Any]:
    """config.json as each project writes it (openpi's and LeRobot's name the Gemma variants)."""
    if layout == "chorus":
        return json.loads(config.to_json())
    vlm, expert = config.names.get("vlm"), config.names.get("expert")
    if vlm is None or expert is None:
        raise ChorusError("openpi/LeRobot config.json names Gemma variants; this config was not built from variants")
    if layout == "openpi":
        return {
            "action_dim": config.action_dim,
            "action_horizon": config.action_horizon,
            "paligemma_variant": vlm,
            "action_expert_variant": expert,
            "precision": config.dtype,
        }
    return {
        "type": "pi05",
        "paligemma_variant": vlm,
        "action_expert_variant": expert,
        "dtype": config.dtype,
        "chunk_size": config.action_horizon,
        "n_action_steps": config.action_horizon,
        "max_state_dim": config.action_dim,
        "max_action_dim": config.action_dim,
        "tokenizer_max_length": config.max_token_len,
        "image_resolution": [config.vision.image_size, config.vision.image_size],
    }


def save_pretrained(
    model: Pi05Model, path: str | Path, *, layout: Layout = "chorus", tie_lm_head: bool = False
) -> Path:
    """Write ``model.safetensors`` + ``config.json`` in ``layout``. ``tie_lm_head`` stores the token
    embedding under PaliGemma's ``lm_head.weight`` name instead (as a tied-weight save does)."""
    return save_state(model.state_dict(), model.config, path, layout=layout, tie_lm_head=tie_lm_head)


def save_state(
    state: dict[str, torch.Tensor],
    config: Pi05Config,
    path: str | Path,
    *,
    layout: Layout = "chorus",
    tie_lm_head: bool = False,
) -> Path:
    """``save_pretrained`` from a state dict in our names (e.g. gathered from sharded processes)."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    sd = {to_layout(k, layout): v.detach().contiguous() for k, v in state.items()}
    if tie_lm_head and layout != "chorus":
        emb = to_layout("vlm.embed_tokens.weight", layout)
        sd[_outer(layout) + LM_HEAD] = sd.pop(emb)
    # The full configuration rides in the safetensors header too: openpi's and LeRobot's config.json do not
    # record the vision tower's heads or the prompt budget, and their loaders ignore header metadata.
    save_file(sd, str(path / WEIGHTS_FILE), metadata={"format": "pt", META_KEY: config.to_json()})
    (path / CONFIG_FILE).write_text(json.dumps(layout_meta(config, layout), indent=2) + "\n")
    return path


def parameter_counts(model: Pi05Model) -> dict[str, int]:
    """Parameters per top-level module, with the token embedding counted apart from the VLM's layers."""
    counts: dict[str, int] = {}
    for name, p in model.named_parameters():
        top = name.split(".")[0]
        if name.startswith("vlm.embed_tokens"):
            top = "vlm.embed_tokens"
        elif top.startswith(("action_", "time_mlp")):
            top = "action/time heads"
        counts[top] = counts.get(top, 0) + p.numel()
    counts["total"] = sum(p.numel() for p in model.parameters())
    return counts
