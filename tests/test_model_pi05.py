"""π0.5 network: shapes, attention structure, cached vs joint passes, the flow-matching loss and its masks."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from chorus.errors import ChorusError
from chorus.models import ModelBatch, Observation, Pi05Model, get_model_config
from chorus.models.config import GemmaConfig, Pi05Config, build_config, gemma_variant
from chorus.models.pi05.attention import make_attention_mask, positions_from_pad
from chorus.models.pi05.model import set_precision, sinusoidal_embedding

SLOTS = ("top", "wrist")


def _batch(cfg: Pi05Config, b: int = 3, seed: int = 0, dims: int = 11) -> ModelBatch:
    g = torch.Generator().manual_seed(seed)
    obs = Observation.fake(cfg, batch_size=b, slots=SLOTS, seed=seed)
    dim_mask = torch.arange(cfg.action_dim).expand(b, -1) < dims
    actions = torch.randn(b, cfg.action_horizon, cfg.action_dim, generator=g) * dim_mask[:, None]
    return ModelBatch(obs, actions, dim_mask, torch.zeros(b, cfg.action_horizon, dtype=torch.bool))


def test_shapes_on_fake_batches(dummy_model: Pi05Model) -> None:
    cfg = dummy_model.config
    batch = _batch(cfg, b=3)
    loss = dummy_model.compute_loss(batch)
    assert loss.shape == (3,) and torch.isfinite(loss).all()
    prefix, _, _ = dummy_model.embed_prefix(batch.obs)
    assert prefix.shape == (3, len(SLOTS) * cfg.vision.num_tokens + cfg.max_token_len, cfg.vlm.width)
    assert dummy_model.sample_actions(batch.obs).shape == (3, cfg.action_horizon, cfg.action_dim)


def test_configurations_are_expressible() -> None:
    assert gemma_variant("dummy") == GemmaConfig(64, 4, 128, 8, 1, 16)  # openpi's dummy widths
    big = get_model_config("pi05")
    assert (big.vlm.width, big.vlm.mlp_dim, big.expert.width, big.vision.width, big.vision.depth) == (
        2048,
        16_384,
        1024,
        1152,
        27,
    )
    cfg = build_config("dummy", "dummy", "tiny/8")  # openpi's dummy Gemma with any vision tower
    model = Pi05Model(cfg)
    assert model.vision.embeddings.position_embedding.weight.shape == (64, 96)
    with pytest.raises(ChorusError, match="share one attention"):
        build_config("dummy", "tiny_expert", "micro/8")


def test_attention_mask_prefix_never_sees_actions() -> None:
    pad = torch.tensor([[1, 1, 0, 1, 1, 1]], dtype=torch.bool)  # one padded prompt token
    ar = torch.tensor([[0, 0, 0, 1, 0, 0]])  # two prefix tokens + pad, then a three-token action block
    m = make_attention_mask(pad, ar)[0]
    assert not m[:2, 3:].any()  # prefix -> actions: never
    assert m[3:, :2].all() and m[3:, 3:].all()  # actions -> prefix and each other
    assert not m[:, 2].any() and not m[2].any()  # padding is neither seen nor sees
    assert positions_from_pad(pad).tolist() == [[0, 1, 1, 2, 3, 4]]


def test_prefix_outputs_do_not_depend_on_actions(dummy_model: Pi05Model) -> None:
    batch = _batch(dummy_model.config)
    tau = torch.full((3,), 0.5)
    p1, s1 = dummy_model.joint_outputs(batch.obs, torch.randn_like(batch.actions), tau)
    p2, s2 = dummy_model.joint_outputs(batch.obs, torch.randn_like(batch.actions), tau)
    _, pad, _ = dummy_model.embed_prefix(batch.obs)
    assert (~pad).any()  # the fake prompts are padded: padding rows see everything and are discarded
    assert torch.equal(p1[pad], p2[pad])
    assert not torch.allclose(s1, s2)


def test_actions_depend_on_prompt_images_and_masks(dummy_model: Pi05Model) -> None:
    batch = _batch(dummy_model.config, b=2)
    x, tau = torch.randn_like(batch.actions), torch.full((2,), 0.3)
    v = dummy_model.predict_velocity(batch.obs, x, tau)
    other_text = dataclasses.replace(batch.obs, tokens=batch.obs.tokens.roll(1, dims=1))
    assert not torch.allclose(v, dummy_model.predict_velocity(other_text, x, tau))
    # Masking sample 0's wrist camera changes sample 0 only.
    masks = {"top": torch.tensor([True, True]), "wrist": torch.tensor([False, True])}
    v2 = dummy_model.predict_velocity(dataclasses.replace(batch.obs, image_masks=masks), x, tau)
    assert not torch.allclose(v2[0], v[0]) and torch.equal(v2[1], v[1])
    # A masked camera's pixels are invisible.
    images = dict(batch.obs.images, wrist=torch.rand_like(batch.obs.images["wrist"]))
    v3 = dummy_model.predict_velocity(dataclasses.replace(batch.obs, images=images, image_masks=masks), x, tau)
    assert torch.equal(v3[0], v2[0])


def test_cached_sampling_equals_uncached(dummy_model: Pi05Model) -> None:
    batch = _batch(dummy_model.config)
    noise = torch.randn_like(batch.actions)
    cached = dummy_model.sample_actions(batch.obs, noise=noise)
    uncached = dummy_model.sample_actions(batch.obs, noise=noise, use_cache=False)
    torch.testing.assert_close(cached, uncached, rtol=1e-5, atol=1e-5)
    assert not torch.allclose(cached, noise)


def _shift_targets(batch: ModelBatch, noise: torch.Tensor, tau: torch.Tensor, where: torch.Tensor):
    """Move the target chunk by 3 where ``where`` holds, and the noise so that x_tau stays the same:
    the model's input is unchanged, only the regression target u = eps - A moves."""
    t = tau[:, None, None]
    delta = 3.0 * where
    actions = batch.actions + delta
    noise2 = noise - (1 - t) / t * delta
    return dataclasses.replace(batch, actions=actions), noise2


def test_padded_dims_and_steps_do_not_count(dummy_model: Pi05Model) -> None:
    cfg = dummy_model.config
    batch = _batch(cfg, b=2, dims=7)
    is_pad = torch.zeros(2, cfg.action_horizon, dtype=torch.bool)
    is_pad[:, -3:] = True
    batch = dataclasses.replace(batch, action_is_pad=is_pad)
    noise, tau = torch.randn_like(batch.actions), torch.tensor([0.4, 0.8])
    base = dummy_model.compute_loss(batch, noise=noise, time=tau)
    real = ~is_pad[:, :, None] & (torch.arange(cfg.action_dim) < 7)  # (B, H, 32)

    masked_batch, masked_noise = _shift_targets(batch, noise, tau, (~real).float())
    torch.testing.assert_close(dummy_model.compute_loss(masked_batch, noise=masked_noise, time=tau), base)

    one_real = torch.zeros_like(real, dtype=torch.float)
    one_real[:, 0, 0] = 1.0  # control: the same move on one real entry must cost something
    real_batch, real_noise = _shift_targets(batch, noise, tau, one_real)
    moved = dummy_model.compute_loss(real_batch, noise=real_noise, time=tau)
    assert ((moved - base).abs() > 1e-3).all()


def test_noise_draws_reuse_the_prefix(dummy_model: Pi05Model) -> None:
    batch = _batch(dummy_model.config, b=2)
    noise, tau = torch.randn_like(batch.actions), torch.tensor([0.3, 0.9])
    one = dummy_model.compute_loss(batch, noise=noise, time=tau)
    # Two identical draws through the cached path average to the one-draw joint-path loss.
    two = dummy_model.compute_loss(
        batch, noise=noise.repeat_interleave(2, 0), time=tau.repeat_interleave(2), noise_draws=2
    )
    torch.testing.assert_close(one, two, rtol=1e-5, atol=1e-6)


def test_loss_falls_when_overfitting_one_batch() -> None:
    torch.manual_seed(0)
    cfg = get_model_config("pi05_dummy")
    model = Pi05Model(cfg)
    batch = _batch(cfg, b=4)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    noise, tau = torch.randn_like(batch.actions), torch.rand(4) * 0.9 + 0.05
    first = model.compute_loss(batch, noise=noise, time=tau).mean().item()
    for _ in range(60):
        opt.zero_grad()
        model.compute_loss(batch, noise=noise, time=tau).mean().backward()
        opt.step()
    last = model.compute_loss(batch, noise=noise, time=tau).mean().item()
    assert last < 0.2 * first, (first, last)


def test_time_embedding_and_sampler_follow_pi05() -> None:
    emb = sinusoidal_embedding(torch.tensor([0.0, 1.0]), 8, 4e-3, 4.0)
    assert emb.shape == (2, 8)
    torch.testing.assert_close(emb[0], torch.tensor([0.0] * 4 + [1.0] * 4))
    model = Pi05Model(get_model_config("pi05_dummy"))
    tau = model.sample_time(20_000, torch.device("cpu"))
    assert tau.min() >= 0.001 and tau.max() <= 1.0
    # Beta(1.5, 1) has mean 0.6: scaled by 0.999 and shifted by 0.001.
    assert abs(tau.mean().item() - (0.6 * 0.999 + 0.001)) < 0.01


def test_bfloat16_keeps_norms_and_patch_embedding_float32(dummy_model: Pi05Model) -> None:
    batch = _batch(dummy_model.config, b=2)
    noise = torch.randn_like(batch.actions)
    ref = dummy_model.sample_actions(batch.obs, noise=noise)
    half = set_precision(dummy_model, "bfloat16")
    dtypes = {n: p.dtype for n, p in half.named_parameters()}
    assert dtypes["vision.embeddings.patch_embedding.weight"] == torch.float32
    assert dtypes["expert.layers.0.input_layernorm.dense.weight"] == torch.float32
    assert dtypes["vlm.norm.weight"] == torch.float32
    assert dtypes["vlm.layers.0.self_attn.q_proj.weight"] == torch.bfloat16
    out = half.sample_actions(batch.obs, noise=noise)
    assert out.dtype == torch.float32
    assert (out - ref).abs().mean() < 0.1 * ref.abs().mean()


def test_padding_rows_stay_finite_in_bfloat16() -> None:
    """A padding query sees nothing; in bf16 its additive mask must not round to -inf (NaN rows)."""
    from chorus.models.pi05.attention import additive_mask, attend

    assert torch.isfinite(additive_mask(torch.zeros(1, 2, 2, dtype=torch.bool), torch.bfloat16)).all()
    q = torch.randn(1, 2, 3, 4, dtype=torch.bfloat16)
    k, v = torch.randn(1, 1, 3, 4, dtype=torch.bfloat16), torch.randn(1, 1, 3, 4, dtype=torch.bfloat16)
    mask = torch.tensor([[[True, True, False], [True, True, False], [False, False, False]]])
    out = attend(q, k, v, mask)
    assert torch.isfinite(out).all()


@pytest.mark.parametrize(
    ("finetune", "draws"), [("full", 1), ("full", 3), ("lora", 1), ("lora", 3), ("lora with dropout", 1)]
)
def test_activation_checkpointing_gives_the_same_loss_and_every_gradient(finetune: str, draws: int) -> None:
    """Per-layer checkpointing (vision layers, joint layers) changes what is kept for backward, never the
    numbers: the loss and every trainable parameter's gradient agree to fp32 tolerance, with LoRA adapters
    (their dropout replayed exactly when a layer is recomputed) and with several noise draws per encoded
    prefix (the cached-prefix path)."""
    from chorus.models.lora import LoraSettings, apply_lora

    from .conftest import randomize_

    cfg = get_model_config("pi05_dummy")
    model = randomize_(Pi05Model(cfg), seed=3)
    if finetune.startswith("lora"):
        model = apply_lora(model, LoraSettings(dropout=0.2 if "dropout" in finetune else 0.0))
        finetune = "lora"
    batch = _batch(cfg, b=4, seed=1)
    g = torch.Generator().manual_seed(7)
    noise = torch.randn(4 * draws, cfg.action_horizon, cfg.action_dim, generator=g)
    time = torch.rand(4 * draws, generator=g) * 0.98 + 0.01
    params = {n: p for n, p in model.named_parameters() if p.requires_grad}
    results = []
    base = model.get_base_model() if finetune == "lora" else model
    for on in (False, True):
        base.activation_checkpointing = on
        saved: list[int] = []

        def pack(t: torch.Tensor, saved: list[int] = saved) -> torch.Tensor:
            saved.append(t.numel() * t.element_size())
            return t

        torch.manual_seed(11)  # the same dropout masks in both runs
        with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
            loss = model.compute_loss(batch, noise=noise, time=time, noise_draws=draws).mean()
        loss.backward()
        # (parameters that reach no output, e.g. the VLM's last MLP in the joint pass, have no gradient)
        results.append((loss.detach(), {n: p.grad.clone() for n, p in params.items() if p.grad is not None},
                        sum(saved)))  # fmt: skip
        model.zero_grad(set_to_none=True)
    (loss_a, grads_a, saved_a), (loss_b, grads_b, saved_b) = results
    assert torch.allclose(loss_a, loss_b, rtol=1e-6, atol=1e-7)
    assert grads_a.keys() == grads_b.keys() and len(grads_a) > 0
    for n in grads_a:
        assert torch.allclose(grads_a[n], grads_b[n], rtol=1e-4, atol=1e-6), n
    assert any(g.abs().sum() > 0 for g in grads_a.values())
    assert saved_b < 0.5 * saved_a  # what forward kept for backward (the checkpointed layers' inputs only)


# ------------------------------------------------------------------------------------- image read-out
def test_look_loss_is_the_fixed_readout_of_each_cameras_mean_image_token(dummy_model: Pi05Model) -> None:
    from chorus.models.pi05.model import look_readout

    cfg = dummy_model.config
    base = _batch(cfg, b=3)
    target = torch.randn(3, 3, generator=torch.Generator().manual_seed(1))
    batch = dataclasses.replace(base, look_target=target)
    prefix, _, _ = dummy_model.embed_prefix(batch.obs)
    n = cfg.vision.num_tokens
    feats = torch.cat([prefix[:, i * n : (i + 1) * n].mean(1) for i in range(len(SLOTS))], dim=1)  # (B, C·D)
    want = (feats @ look_readout(feats.shape[1], 3) - target).square().mean(1)
    torch.testing.assert_close(dummy_model.look_loss(batch.obs, prefix, target), want)
    assert torch.equal(look_readout(feats.shape[1], 3), look_readout(feats.shape[1], 3))  # one fixed draw
    # The total is the flow loss plus the weighted read-out, through either path (1 or 4 draws).
    for draws in (1, 4):
        noise = torch.randn(3 * draws, cfg.action_horizon, cfg.action_dim, generator=torch.Generator().manual_seed(2))
        tau = torch.linspace(0.1, 0.9, 3 * draws)
        plain = dummy_model.compute_loss(base, noise=noise, time=tau, noise_draws=draws)
        same = dummy_model.compute_loss(batch, noise=noise, time=tau, noise_draws=draws)  # look_weight 0
        both = dummy_model.compute_loss(batch, noise=noise, time=tau, noise_draws=draws, look_weight=0.5)
        torch.testing.assert_close(same, plain)
        torch.testing.assert_close(both, plain + 0.5 * want, rtol=1e-5, atol=1e-6)


def test_the_token_readout_reads_every_image_token_through_its_own_columns(dummy_model: Pi05Model) -> None:
    from chorus.errors import ChorusError
    from chorus.models.pi05.model import look_readout

    cfg = dummy_model.config
    batch = _batch(cfg, b=3)
    target = torch.randn(3, 2, generator=torch.Generator().manual_seed(3))
    prefix, _, _ = dummy_model.embed_prefix(batch.obs)
    n = cfg.vision.num_tokens
    feats = prefix[:, : len(SLOTS) * n].flatten(1)  # (B, C·n·D): token by token, camera by camera
    want = (feats @ look_readout(feats.shape[1], 2) - target).square().mean(1)
    torch.testing.assert_close(dummy_model.look_loss(batch.obs, prefix, target, "tokens"), want)
    # Two of one camera's tokens swapped: the mean cannot tell, the token read-out can.
    swapped = prefix.clone()
    swapped[:, [0, 1]] = prefix[:, [1, 0]]
    mean = [dummy_model.look_loss(batch.obs, p, target, "mean") for p in (prefix, swapped)]
    tokens = [dummy_model.look_loss(batch.obs, p, target, "tokens") for p in (prefix, swapped)]
    torch.testing.assert_close(mean[0], mean[1])
    assert not torch.allclose(tokens[0], tokens[1])
    with pytest.raises(ChorusError, match="look pool must be one of"):
        dummy_model.look_loss(batch.obs, prefix, target, "max")


def test_an_absent_camera_adds_nothing_to_the_readout(dummy_model: Pi05Model) -> None:
    cfg = dummy_model.config
    batch = _batch(cfg, b=2)
    target = torch.zeros(2, 3)
    masks = {**batch.obs.image_masks, SLOTS[1]: torch.tensor([True, False])}
    obs = dataclasses.replace(batch.obs, image_masks=masks)
    other = dict(obs.images)
    other[SLOTS[1]] = torch.rand_like(other[SLOTS[1]]) * 2 - 1
    obs2 = dataclasses.replace(obs, images=other)
    a = dummy_model.look_loss(obs, dummy_model.embed_prefix(obs)[0], target)
    b = dummy_model.look_loss(obs2, dummy_model.embed_prefix(obs2)[0], target)
    assert a[1] == b[1] and a[0] != b[0]  # sample 1's missing camera is not read; sample 0's is


def test_training_on_the_readout_makes_the_image_tokens_carry_the_target() -> None:
    """Targets that are a function of the image (its mean colour): a few steps on the read-out alone fit
    them, which a model that does not encode them in its tokens cannot."""
    torch.manual_seed(0)
    cfg = get_model_config("pi05_dummy")
    model = Pi05Model(cfg)
    batch = _batch(cfg, b=8)
    target = torch.stack([batch.obs.images[s].mean(dim=(2, 3)) for s in SLOTS[:1]], 1).flatten(1) * 10  # (8, 3)
    target = (target - target.mean(0)) / target.std(0)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    first = model.look_loss(batch.obs, model.embed_prefix(batch.obs)[0], target).mean().item()
    for _ in range(40):
        opt.zero_grad()
        model.look_loss(batch.obs, model.embed_prefix(batch.obs)[0], target).mean().backward()
        opt.step()
    last = model.look_loss(batch.obs, model.embed_prefix(batch.obs)[0], target).mean().item()
    assert last < 0.1 * first, (first, last)
