"""π0.5: SigLIP + Gemma VLM over the prefix (images, prompt with discretised state), a Gemma action expert
with adaRMSNorm over the noisy action chunk, joint attention per layer, flow matching.

>>> import torch
>>> from chorus.models.config import get_model_config
>>> cfg = get_model_config("pi05_dummy")
>>> model = Pi05Model(cfg).eval()
>>> obs = Observation.fake(cfg, batch_size=2, slots=("top", "wrist"))
>>> model.sample_actions(obs).shape
torch.Size([2, 8, 32])
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass, fields

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from chorus.errors import ChorusError
from chorus.models.config import Pi05Config
from chorus.models.pi05.attention import KVCache, make_attention_mask, positions_from_pad, run_streams
from chorus.models.pi05.gemma import GemmaStream
from chorus.models.pi05.guidance import Inpainting
from chorus.models.pi05.siglip import SiglipVisionTower


@dataclass(frozen=True)
class Observation:
    """What the model sees of one robot (batched); nothing robot-specific beyond this."""

    images: Mapping[str, Tensor]  # slot -> (B, 3, S, S) float in [-1, 1]
    image_masks: Mapping[str, Tensor]  # slot -> (B,) bool: False = this robot has no such camera
    tokens: Tensor  # (B, L) long: identity + task + discretised state, π0.5's prompt format
    token_mask: Tensor  # (B, L) bool

    @property
    def batch_size(self) -> int:
        return self.tokens.shape[0]

    def to(self, device: torch.device | str) -> Observation:
        return Observation(
            {k: v.to(device) for k, v in self.images.items()},
            {k: v.to(device) for k, v in self.image_masks.items()},
            self.tokens.to(device),
            self.token_mask.to(device),
        )

    @classmethod
    def fake(
        cls, cfg: Pi05Config, *, batch_size: int = 1, slots: tuple[str, ...] = ("top",), seed: int = 0
    ) -> Observation:
        """Random images and tokens of the right shapes (for tests and benchmarks)."""
        g = torch.Generator().manual_seed(seed)
        s = cfg.vision.image_size
        images = {k: torch.rand(batch_size, 3, s, s, generator=g) * 2 - 1 for k in slots}
        masks = {k: torch.ones(batch_size, dtype=torch.bool) for k in slots}
        tokens = torch.randint(0, cfg.vocab_size, (batch_size, cfg.max_token_len), generator=g)
        lens = torch.randint(cfg.max_token_len // 2, cfg.max_token_len + 1, (batch_size,), generator=g)
        token_mask = torch.arange(cfg.max_token_len)[None] < lens[:, None]
        return cls(images, masks, tokens * token_mask, token_mask)


@dataclass(frozen=True)
class ModelBatch:
    """An observation with its target action chunk and which entries of it count in the loss."""

    obs: Observation
    actions: Tensor  # (B, H, 32) normalised, zero-padded
    action_dim_mask: Tensor  # (B, 32) bool: the robot's real action dims
    action_is_pad: Tensor  # (B, H) bool: steps past the episode's end (edge-repeated, not learned)
    look_target: Tensor | None = None  # (B, k) normalised: what the cameras show (training's image read-out)

    def to(self, device: torch.device | str) -> ModelBatch:
        return ModelBatch(*(None if (v := getattr(self, f.name)) is None else v.to(device) for f in fields(self)))


def sinusoidal_embedding(tau: Tensor, dim: int, min_period: float, max_period: float) -> Tensor:
    """tau (B,) in [0, 1] -> (B, dim): sin and cos at periods geometric from min_period to max_period."""
    fraction = torch.linspace(0.0, 1.0, dim // 2, dtype=torch.float64, device=tau.device)
    period = min_period * (max_period / min_period) ** fraction
    angle = tau.double()[:, None] * (2 * math.pi / period)[None]
    return torch.cat([angle.sin(), angle.cos()], dim=1).float()


LOOK_POOLS = ("mean", "tokens")


@functools.lru_cache(maxsize=8)
def look_readout(in_dim: int, out_dim: int) -> Tensor:
    """The image read-out's fixed matrix (in_dim, out_dim): Gaussian, columns of norm ~1, always the same
    draw. Fixed rather than learned so the tokens themselves must carry the target at unit gain: a learned
    head could scale small features up, and leave the representation the action expert reads unchanged."""
    g = torch.Generator().manual_seed(20261218)
    return torch.randn(in_dim, out_dim, generator=g) / math.sqrt(in_dim)


@dataclass
class PrefixCache:
    """The prefix encoded once per query: per-layer keys/values and which prefix tokens are real."""

    kv: KVCache
    pad: Tensor  # (B, Lp) bool


class Pi05Model(nn.Module):
    """π0.5's network. ``compute_loss(batch) -> (B,)``; ``sample_actions(obs) -> (B, H, 32)``.

    Parameter names map onto openpi's PyTorch layout by prefix (see ``chorus.models.weights``).
    ``activation_checkpointing``: in training (grad enabled), keep only each transformer layer's input
    for backward and run the layer again when its gradients are due (vision layers, and the joint layer
    of both streams); the same loss and gradients for far less memory (``chorus model memory``).
    """

    activation_checkpointing: bool = False
    last_look_loss: Tensor | None = None  # the last training batch's image read-out error (look_weight > 0)

    def __init__(self, config: Pi05Config) -> None:
        super().__init__()
        self.config = config
        c = config
        self.vision = SiglipVisionTower(c.vision)
        self.vision_proj = nn.Linear(c.vision.width, c.vlm.width)  # PaliGemma's multi-modal projector
        self.vlm = GemmaStream(c.vlm, vocab_size=c.vocab_size, adaptive=False)
        self.expert = GemmaStream(c.expert, vocab_size=None, adaptive=True)
        self.action_in_proj = nn.Linear(c.action_dim, c.expert.width)
        self.action_out_proj = nn.Linear(c.expert.width, c.action_dim)
        self.time_mlp_in = nn.Linear(c.expert.width, c.expert.width)
        self.time_mlp_out = nn.Linear(c.expert.width, c.expert.width)
        self._init_weights()

    def _init_weights(self) -> None:
        for name, m in self.named_modules():
            if isinstance(m, nn.Linear) and ".dense" not in name and not name.endswith("dense"):
                nn.init.normal_(m.weight, std=0.02)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
            elif isinstance(m, nn.Embedding):
                nn.init.normal_(m.weight, std=0.02)

    def _random_layers(self) -> bool:
        """Whether a layer draws random numbers in this pass (active dropout, e.g. LoRA's): only then must a
        checkpointed layer's recomputation replay the random state."""
        if not (self.activation_checkpointing and self.training):
            return False
        return any(isinstance(m, nn.Dropout) and m.p > 0 and m.training for m in self.modules())

    @property
    def streams(self) -> tuple[GemmaStream, GemmaStream]:
        return self.vlm, self.expert

    # ------------------------------------------------------------------------------------------ embedding
    def embed_images(self, images: Tensor) -> Tensor:
        """(B, 3, S, S) -> (B, num_tokens, vlm width)."""
        feats = self.vision(images, checkpoint=self.activation_checkpointing, preserve_rng=self._random_layers())
        return self.vision_proj(feats.to(self.vision_proj.weight.dtype))

    def embed_prefix(self, obs: Observation) -> tuple[Tensor, Tensor, Tensor]:
        """-> tokens (B, Lp, D), pad (B, Lp) bool, ar (B, Lp) int (all zero: the prefix is bidirectional)."""
        b = obs.batch_size
        slots = list(obs.images)
        embs, pads = [], []
        if slots:
            stacked = torch.cat([obs.images[s] for s in slots], dim=0)  # (C·B, 3, S, S): one vision pass
            img = self.embed_images(stacked).split(b, dim=0)
            n = img[0].shape[1]
            for s, e in zip(slots, img, strict=True):
                embs.append(e)
                pads.append(obs.image_masks[s].bool()[:, None].expand(b, n))
        lang = self.vlm.embed_tokens(obs.tokens)
        embs.append(lang * math.sqrt(lang.shape[-1]))  # text embeddings scaled by sqrt(width); images not
        pads.append(obs.token_mask.bool())
        dtype = self.vlm.layers[0].self_attn.q_proj.weight.dtype
        x = torch.cat([e.to(dtype) for e in embs], dim=1)
        pad = torch.cat(pads, dim=1)
        return x, pad, torch.zeros_like(pad, dtype=torch.long)

    def embed_suffix(self, x_t: Tensor, tau: Tensor) -> tuple[Tensor, Tensor]:
        """x_t (B, H, 32), tau (B,) -> action tokens (B, H, De) and the adaRMS condition (B, De)."""
        t = sinusoidal_embedding(tau, self.config.expert.width, self.config.min_period, self.config.max_period)
        t = F.silu(self.time_mlp_in(t.to(self.time_mlp_in.weight.dtype)))
        cond = F.silu(self.time_mlp_out(t))
        tokens = self.action_in_proj(x_t.to(self.action_in_proj.weight.dtype))
        return tokens, cond

    def _suffix_masks(self, b: int, h: int, device: torch.device) -> tuple[Tensor, Tensor]:
        pad = torch.ones(b, h, dtype=torch.bool, device=device)
        ar = torch.zeros(b, h, dtype=torch.long, device=device)
        ar[:, 0] = 1  # a new block: the prefix cannot attend to any action token
        return pad, ar

    def _velocity(self, expert_out: Tensor) -> Tensor:
        h = self.config.action_horizon
        out = expert_out[:, -h:]
        return self.action_out_proj(out.to(self.action_out_proj.weight.dtype)).float()

    # ------------------------------------------------------------------------------------------ training
    def sample_time(self, b: int, device: torch.device) -> Tensor:
        a, bb = self.config.time_beta
        dist = torch.distributions.Beta(torch.tensor(a, device=device), torch.tensor(bb, device=device))
        return dist.sample((b,)) * 0.999 + 0.001

    def predict_velocity(self, obs: Observation, x_t: Tensor, tau: Tensor) -> Tensor:
        """One joint pass over prefix and suffix (training's path) -> v (B, H, 32)."""
        return self._velocity(self.joint_outputs(obs, x_t, tau)[1])

    def joint_outputs(self, obs: Observation, x_t: Tensor, tau: Tensor) -> tuple[Tensor, Tensor]:
        """Both streams' final hidden states: prefix (B, Lp, Dv) and actions (B, H, De)."""
        prefix, p_pad, p_ar = self.embed_prefix(obs)
        suffix, cond = self.embed_suffix(x_t, tau)
        s_pad, s_ar = self._suffix_masks(*x_t.shape[:2], x_t.device)
        pad = torch.cat([p_pad, s_pad], dim=1)
        mask = make_attention_mask(pad, torch.cat([p_ar, s_ar], dim=1))
        outs, _ = run_streams(
            self.streams,
            [prefix, suffix.to(prefix.dtype)],
            [None, cond],
            positions_from_pad(pad),
            mask,
            rope_theta=self.config.rope_theta,
            checkpoint=self.activation_checkpointing,
            checkpoint_last=False,  # the loss follows the last layer: its backward comes first
            preserve_rng=self._random_layers(),
        )
        return outs[0], outs[1]

    def look_loss(self, obs: Observation, prefix: Tensor, target: Tensor, pool: str = "mean") -> Tensor:
        """Per sample (B,): squared error of the fixed read-out (:func:`look_readout`) of the image tokens
        against ``target`` (B, k). ``prefix``: the embedded prefix (B, Lp, D), images first. ``pool``:
        "mean" reads each camera's mean token (D numbers a camera), "tokens" every token (n·D a camera: a
        token's place in the image is then its own column of the read-out)."""
        if pool not in LOOK_POOLS:
            raise ChorusError(f"look pool must be one of {LOOK_POOLS}, got '{pool}'")
        slots = list(obs.images)
        b, c = target.shape[0], len(slots)
        n = self.config.vision.num_tokens  # tokens per image
        img = prefix[:, : c * n].float().reshape(b, c, n, -1)  # (B, C, n, D)
        img = img.mean(2) if pool == "mean" else img.flatten(2)  # (B, C, D) or (B, C, n·D)
        present = torch.stack([obs.image_masks[s] for s in slots], dim=1).float()  # (B, C)
        feats = (img * present[..., None]).flatten(1)  # (B, C·D) or (B, C·n·D)
        pred = feats @ look_readout(feats.shape[1], target.shape[1]).to(feats.device)  # (B, k)
        return (pred - target.float()).square().mean(1)

    def compute_loss(
        self,
        batch: ModelBatch,
        *,
        noise: Tensor | None = None,
        time: Tensor | None = None,
        noise_draws: int = 1,
        look_weight: float = 0.0,
        look_pool: str = "mean",
    ) -> Tensor:
        """Flow-matching loss per sample (B,): mean squared error of the velocity over the robot's real
        action dims and the chunk's real steps only.

        x_tau = tau·eps + (1 - tau)·A, target u = eps - A. ``noise_draws`` = k > 1 encodes the prefix once and
        reuses it for k (eps, tau) draws of the chunk (the vision and VLM cost is paid once); then a given
        ``noise`` is (B·k, H, 32) and ``time`` (B·k,), sample-major. Returns the mean over the draws, plus
        ``look_weight`` × :meth:`look_loss` (pooled by ``look_pool``) where the batch has a look target.
        """
        actions = batch.actions.float()
        b = actions.shape[0]
        if noise_draws > 1:
            actions = actions.repeat_interleave(noise_draws, dim=0)
        if noise is None:
            noise = torch.randn_like(actions)
        if time is None:
            time = self.sample_time(actions.shape[0], actions.device)
        t = time[:, None, None]
        x_t = t * noise + (1 - t) * actions
        u_t = noise - actions
        look = look_weight > 0 and batch.look_target is not None
        prefix = None
        if noise_draws == 1 and not look:
            v_t = self.predict_velocity(batch.obs, x_t, time)
        else:  # the prefix once (its tokens also feed the read-out), then the expert per draw
            prefix = self.embed_prefix(batch.obs)
            cache = self.encode_prefix(batch.obs, prefix=prefix)
            if noise_draws > 1:
                cache = PrefixCache(
                    [(k.repeat_interleave(noise_draws, 0), v.repeat_interleave(noise_draws, 0)) for k, v in cache.kv],
                    cache.pad.repeat_interleave(noise_draws, 0),
                )
            v_t = self.denoise(cache, x_t, time)
        err = (v_t - u_t).square()  # (B·draws, H, 32)
        mask = batch.action_dim_mask.bool()[:, None, :] & ~batch.action_is_pad.bool()[:, :, None]  # (B, H, 32)
        if noise_draws > 1:
            mask = mask.repeat_interleave(noise_draws, dim=0)
        per = (err * mask).sum(dim=(1, 2)) / mask.sum(dim=(1, 2)).clamp(min=1)
        per = per.view(b, noise_draws).mean(dim=1)
        if look:
            assert prefix is not None and batch.look_target is not None
            look_per = self.look_loss(batch.obs, prefix[0], batch.look_target, look_pool)
            self.last_look_loss = look_per.detach().mean()  # for the trainer's log (unweighted)
            per = per + look_weight * look_per
        return per

    def forward(
        self,
        batch: ModelBatch,
        *,
        noise: Tensor | None = None,
        time: Tensor | None = None,
        noise_draws: int = 1,
        look_weight: float = 0.0,
        look_pool: str = "mean",
    ) -> Tensor:
        """The training forward pass is the loss (so data-parallel wrappers see a plain ``forward``)."""
        return self.compute_loss(
            batch, noise=noise, time=time, noise_draws=noise_draws, look_weight=look_weight, look_pool=look_pool
        )

    # ------------------------------------------------------------------------------------------ inference
    def encode_prefix(self, obs: Observation, *, prefix: tuple[Tensor, Tensor, Tensor] | None = None) -> PrefixCache:
        """Run the VLM over images + prompt once; keep every layer's keys/values for the denoising steps.
        ``prefix``: :meth:`embed_prefix`'s output when the caller has it already."""
        prefix, pad, ar = self.embed_prefix(obs) if prefix is None else prefix
        _, kv = run_streams(
            self.streams,
            [prefix, None],
            [None, None],
            positions_from_pad(pad),
            make_attention_mask(pad, ar),
            rope_theta=self.config.rope_theta,
            keep_kv=True,
            checkpoint=self.activation_checkpointing,
            preserve_rng=self._random_layers(),
        )
        assert kv is not None
        return PrefixCache(kv, pad)

    def denoise(self, cache: PrefixCache, x_t: Tensor, tau: Tensor) -> Tensor:
        """The action expert alone on the chunk, attending to the cached prefix -> v (B, H, 32)."""
        b, h = x_t.shape[:2]
        suffix, cond = self.embed_suffix(x_t, tau)
        s_pad, s_ar = self._suffix_masks(b, h, x_t.device)
        lp = cache.pad.shape[1]
        # Actions see every real prefix token and every action token.
        mask = torch.cat([cache.pad[:, None, :].expand(b, h, lp), make_attention_mask(s_pad, s_ar)], dim=2)
        positions = positions_from_pad(s_pad, offset=cache.pad.long().sum(dim=1, keepdim=True))
        dtype = self.expert.layers[0].self_attn.q_proj.weight.dtype
        outs, _ = run_streams(
            self.streams,
            [None, suffix.to(dtype)],
            [None, cond],
            positions,
            mask,
            rope_theta=self.config.rope_theta,
            past=cache.kv,
            checkpoint=self.activation_checkpointing,
            checkpoint_last=False,
            preserve_rng=self._random_layers(),
        )
        return self._velocity(outs[1])

    @torch.no_grad()
    def sample_actions(
        self,
        obs: Observation,
        *,
        noise: Tensor | None = None,
        num_steps: int | None = None,
        use_cache: bool = True,
        noise_scale: float = 1.0,
        inpaint: Inpainting | None = None,
    ) -> Tensor:
        """Integrate the flow from tau = 1 (noise) to 0 with Euler steps -> actions (B, H, 32), normalised.

        ``noise_scale`` multiplies the drawn starting noise (1: π0.5's sampling; 0: the deterministic chunk
        the flow carries the origin to); a given ``noise`` is used as it is. ``use_cache=False`` re-encodes
        the prefix jointly at every step (slower; the same result). ``inpaint``: real-time chunking, each
        step guided towards the chunk still executing and its frozen prefix kept (``guidance.py``).
        """
        c = self.config
        steps = num_steps or c.num_steps
        b = obs.batch_size
        device = obs.tokens.device
        if noise is None:
            noise = noise_scale * torch.randn(b, c.action_horizon, c.action_dim, device=device)
        x = noise.float()
        cache = self.encode_prefix(obs) if use_cache else None
        dt = -1.0 / steps
        guided = inpaint is not None and inpaint.max_guidance > 0
        for i in range(steps):
            t = 1.0 + i * dt
            tau = torch.full((b,), t, device=device)
            if guided:
                v = self._guided_velocity(obs, cache, x, tau, t, inpaint)
            else:
                v = self.denoise(cache, x, tau) if cache is not None else self.predict_velocity(obs, x, tau)
            x = x + dt * v
        return x if inpaint is None else inpaint.freeze(x)

    def _guided_velocity(
        self, obs: Observation, cache: PrefixCache | None, x: Tensor, tau: Tensor, t: float, inpaint: Inpainting
    ) -> Tensor:
        """v - w(t) (∂â/∂x)^T [W ⊙ (target - â)], â = x - t v: one vector-Jacobian product per step."""
        with torch.enable_grad():
            xg = x.detach().requires_grad_(True)  # (B, H, 32)
            v = self.denoise(cache, xg, tau) if cache is not None else self.predict_velocity(obs, xg, tau)
            clean = xg - t * v  # the step's estimate of the finished chunk
            err = (inpaint.target.to(clean) - clean.detach()) * inpaint.weights.to(clean)
            (g,) = torch.autograd.grad(clean, xg, grad_outputs=err)
        return (v - inpaint.guidance_weight(t) * g).detach()


#: Parameters that stay float32 when the rest of the model is cast to bfloat16 (openpi's choice).
FLOAT32_PARAMS = (
    "patch_embedding",
    "embeddings.stem.",
    "position_embedding",
    "input_layernorm",
    "post_attention_layernorm",
    ".norm.",
)


def set_precision(model: Pi05Model, dtype: str) -> Pi05Model:
    """Cast to ``float32`` or ``bfloat16``; in bf16, patch/position embeddings and RMSNorms stay fp32."""
    if dtype == "float32":
        return model.float()
    if dtype != "bfloat16":
        raise ValueError(f"unknown precision '{dtype}' (float32 or bfloat16)")
    model.to(torch.bfloat16)
    for name, p in model.named_parameters():
        if any(s in f".{name}" for s in FLOAT32_PARAMS):
            p.data = p.data.float()
    return model
