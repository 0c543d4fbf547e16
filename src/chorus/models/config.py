"""Configurations of the π0.5 backbone: Gemma widths, the SigLIP tower, and named presets.

The variant names are openpi's (``gemma_2b``, ``gemma_300m``, ``dummy``) so that a real checkpoint's
``config.json`` resolves to the same shapes; ``tiny_*`` variants are ours, sized to train on a CPU.

>>> cfg = get_model_config("pi05_tiny")
>>> cfg.vlm.width, cfg.expert.width, cfg.vision.num_tokens, cfg.action_dim
(128, 64, 16, 32)
>>> get_model_config("pi05").vision.num_tokens
256
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any, Literal

from chorus.errors import ChorusError, did_you_mean

#: PaliGemma's vocabulary: the real checkpoints' embedding table has this many rows.
PALIGEMMA_VOCAB_SIZE = 257_152

TokenizerKind = Literal["offline", "paligemma"]
Dtype = Literal["float32", "bfloat16"]


@dataclass(frozen=True)
class GemmaConfig:
    """One Gemma decoder stream (the VLM or the action expert)."""

    width: int  # model width (hidden size)
    depth: int  # number of decoder layers
    mlp_dim: int  # GeGLU hidden width
    num_heads: int  # query heads
    num_kv_heads: int  # key/value heads (1 = multi-query attention, as in Gemma 2B)
    head_dim: int  # per-head width; q/k/v project to heads x head_dim, independent of `width`

    def __post_init__(self) -> None:
        if self.num_heads % self.num_kv_heads:
            raise ChorusError(f"num_heads={self.num_heads} is not a multiple of num_kv_heads={self.num_kv_heads}")
        if self.head_dim % 2:
            raise ChorusError(f"head_dim={self.head_dim} must be even for rotary embeddings")


@dataclass(frozen=True)
class VisionConfig:
    """A SigLIP-style ViT: patch conv, learned positions, pre-LN blocks, final LayerNorm; optionally a
    convolutional stem in front of the patch conv (Xiao et al. 2021, "Early convolutions help transformers
    see better"), which keeps the token count and sees below a patch's size."""

    image_size: int  # square input side, pixels
    patch_size: int  # conv kernel = stride, pixels (with a stem: the pixels one token covers)
    width: int
    depth: int
    mlp_dim: int
    num_heads: int
    #: output channels of 3x3 stride-2 convolutions (GELU after each) ahead of the patch conv, which then
    #: takes patch_size / 2^len(stem) of the stem's output per token; () is SigLIP's single patch conv
    stem: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "stem", tuple(int(c) for c in self.stem))  # JSON gives a list
        if self.image_size % self.patch_size:
            raise ChorusError(f"image_size={self.image_size} is not a multiple of patch_size={self.patch_size}")
        if any(c < 1 for c in self.stem) or self.patch_size % (2 ** len(self.stem)):
            raise ChorusError(
                f"a stem of {len(self.stem)} stride-2 convolutions needs a patch_size divisible by "
                f"{2 ** len(self.stem)} and positive channels, got patch_size={self.patch_size}, stem={self.stem}"
            )
        if self.width % self.num_heads:
            raise ChorusError(f"vision width={self.width} is not a multiple of num_heads={self.num_heads}")

    @property
    def num_tokens(self) -> int:
        """Image tokens per camera."""
        return (self.image_size // self.patch_size) ** 2

    @property
    def patch_kernel(self) -> int:
        """The patch conv's kernel and stride, on the stem's output (the image itself without a stem)."""
        return self.patch_size // (2 ** len(self.stem))


GEMMA_VARIANTS: dict[str, GemmaConfig] = {
    "gemma_2b": GemmaConfig(width=2048, depth=18, mlp_dim=16_384, num_heads=8, num_kv_heads=1, head_dim=256),
    "gemma_300m": GemmaConfig(width=1024, depth=18, mlp_dim=4096, num_heads=8, num_kv_heads=1, head_dim=256),
    "dummy": GemmaConfig(width=64, depth=4, mlp_dim=128, num_heads=8, num_kv_heads=1, head_dim=16),
    "tiny_vlm": GemmaConfig(width=128, depth=4, mlp_dim=256, num_heads=4, num_kv_heads=1, head_dim=32),
    "tiny_expert": GemmaConfig(width=64, depth=4, mlp_dim=128, num_heads=4, num_kv_heads=1, head_dim=32),
}

VISION_VARIANTS: dict[str, VisionConfig] = {
    # SigLIP So400m/14 at 224 px, as in PaliGemma (256 tokens per image).
    "so400m/14": VisionConfig(image_size=224, patch_size=14, width=1152, depth=27, mlp_dim=4304, num_heads=16),
    "tiny/8": VisionConfig(image_size=64, patch_size=8, width=96, depth=3, mlp_dim=192, num_heads=4),
    # 16 tokens per 64 px camera: the prefix of two cameras + prompt is ~70 tokens instead of ~165, which
    # makes a CPU training step about twice as fast (docs/model.md).
    "tiny/16": VisionConfig(image_size=64, patch_size=16, width=96, depth=3, mlp_dim=192, num_heads=4),
    # the same 16 tokens, through three stride-2 convolutions (64 -> 32 -> 16 -> 8 px) and a 2x2 patch conv
    "tiny/16c": VisionConfig(
        image_size=64, patch_size=16, width=96, depth=3, mlp_dim=192, num_heads=4, stem=(24, 48, 96)
    ),
    "micro/8": VisionConfig(image_size=32, patch_size=8, width=32, depth=1, mlp_dim=64, num_heads=2),
}


@dataclass(frozen=True)
class Pi05Config:
    """The whole backbone: vision tower, VLM, action expert, flow-matching head and prompt budget."""

    vlm: GemmaConfig
    expert: GemmaConfig
    vision: VisionConfig
    action_dim: int = 32  # padded action (and state) width
    action_horizon: int = 50  # H: actions per chunk
    max_token_len: int = 200  # prompt tokens (identity + task + discretised state), padded/truncated to this
    tokenizer: TokenizerKind = "offline"  # "paligemma" reads PaliGemma's SentencePiece model from a local file
    vocab_size: int = 4096  # embedding rows; PALIGEMMA_VOCAB_SIZE for real checkpoints
    state_bins: int = 256  # the normalised state is discretised into this many bins inside the prompt
    num_steps: int = 10  # Euler steps when sampling, from tau = 1 (noise) to tau = 0
    time_beta: tuple[float, float] = (1.5, 1.0)  # tau ~ Beta(a, b) * 0.999 + 0.001 in training
    min_period: float = 4e-3  # sinusoidal flow-time embedding periods
    max_period: float = 4.0
    rope_theta: float = 10_000.0
    dtype: Dtype = "float32"  # parameter dtype; bf16 on GPUs keeps norms and embeddings of the patch in fp32
    names: dict[str, str] = field(default_factory=dict)  # variant names this was built from (for reports)

    def __post_init__(self) -> None:
        a, b = self.vlm, self.expert
        if (a.depth, a.num_heads, a.num_kv_heads, a.head_dim) != (b.depth, b.num_heads, b.num_kv_heads, b.head_dim):
            raise ChorusError(
                "the VLM and the action expert share one attention per layer, so depth, heads, kv heads and "
                f"head_dim must match: VLM {a}, expert {b}"
            )
        if self.expert.width % 2:
            raise ChorusError("the action expert width must be even (sinusoidal time embedding)")

    def replace(self, **changes: Any) -> Pi05Config:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Pi05Config:
        d = dict(d)
        try:
            d["vlm"] = GemmaConfig(**d["vlm"])
            d["expert"] = GemmaConfig(**d["expert"])
            d["vision"] = VisionConfig(**d["vision"])
            d["time_beta"] = tuple(d.get("time_beta", (1.5, 1.0)))
            known = {f.name for f in dataclasses.fields(cls)}
            unknown = sorted(set(d) - known)
            if unknown:
                raise ChorusError(f"unknown model config fields {unknown}")
            return cls(**d)
        except (KeyError, TypeError) as e:
            raise ChorusError(f"malformed model config: {e}") from None

    def to_json(self) -> str:
        return json.dumps({"format": "chorus.pi05/v1", **self.to_dict()}, indent=2)


def gemma_variant(name: str) -> GemmaConfig:
    if name.endswith("_lora"):  # openpi names its LoRA variants separately; the widths are the same
        name = name[: -len("_lora")]
    if name not in GEMMA_VARIANTS:
        raise ChorusError(f"unknown Gemma variant '{name}'{did_you_mean(name, GEMMA_VARIANTS)}")
    return GEMMA_VARIANTS[name]


def vision_variant(name: str) -> VisionConfig:
    if name not in VISION_VARIANTS:
        raise ChorusError(f"unknown vision variant '{name}'{did_you_mean(name, VISION_VARIANTS)}")
    return VISION_VARIANTS[name]


def build_config(vlm: str, expert: str, vision: str, **kw: Any) -> Pi05Config:
    names = {"vlm": vlm, "expert": expert, "vision": vision}
    return Pi05Config(
        vlm=gemma_variant(vlm), expert=gemma_variant(expert), vision=vision_variant(vision), names=names, **kw
    )


_PRESETS: dict[str, Pi05Config] = {}


def register_model_config(name: str, config: Pi05Config) -> None:
    """Add a named model configuration (names are unique)."""
    if name in _PRESETS:
        raise ChorusError(f"model config '{name}' is already registered")
    _PRESETS[name] = config


def get_model_config(name: str) -> Pi05Config:
    if name not in _PRESETS:
        raise ChorusError(f"unknown model config '{name}'{did_you_mean(name, _PRESETS)}")
    return _PRESETS[name]


def list_model_configs() -> list[str]:
    return sorted(_PRESETS)


def same_architecture(a: Pi05Config, b: Pi05Config) -> bool:
    """The same shapes and settings, whatever the variants are called and whichever dtype they load in."""
    da, db = a.to_dict(), b.to_dict()
    for d in (da, db):
        d.pop("names", None)
        d.pop("dtype", None)
    return da == db


def config_name_of(config: Pi05Config) -> str | None:
    """The registered model config with ``config``'s architecture (the first by name), or None."""
    return next((n for n in sorted(_PRESETS) if same_architecture(_PRESETS[n], config)), None)


# Full size: real π0.5 weights (PaliGemma 2B + Gemma 300M expert, SigLIP So400m/14), prompt of 200 tokens.
register_model_config(
    "pi05",
    build_config("gemma_2b", "gemma_300m", "so400m/14", tokenizer="paligemma", vocab_size=PALIGEMMA_VOCAB_SIZE),
)
# Trains on a laptop CPU: 64 px cameras in 16 px patches (16 tokens each), ~1.7 M parameters, the offline tokenizer.
register_model_config("pi05_tiny", build_config("tiny_vlm", "tiny_expert", "tiny/16", max_token_len=96))
register_model_config("pi05_tiny_stem", build_config("tiny_vlm", "tiny_expert", "tiny/16c", max_token_len=96))
# openpi's `dummy` Gemma widths for both streams, with a micro vision tower: for fast tests.
register_model_config(
    "pi05_dummy", build_config("dummy", "dummy", "micro/8", max_token_len=64, action_horizon=8, vocab_size=1024)
)
