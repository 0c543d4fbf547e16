"""LoRA through PEFT: the paper's ranks, what trains and what stays frozen, merging, adapter files."""

from __future__ import annotations

import json
from pathlib import Path

import torch

from chorus.models import ModelBatch, Observation, Pi05Model, get_model_config
from chorus.models.lora import LoraSettings, apply_lora, load_adapter, merge, save_adapter, trainable_counts

from .conftest import randomize_


def _expected_lora(cfg, rank: int) -> int:
    """rank x (in + out) for q, k, v, o, gate, up, down in every layer."""
    d, q, kv, m = cfg.width, cfg.num_heads * cfg.head_dim, cfg.num_kv_heads * cfg.head_dim, cfg.mlp_dim
    per_layer = (d + q) + 2 * (d + kv) + (q + d) + 2 * (d + m) + (m + d)
    return rank * per_layer * cfg.depth


def _batch(cfg, b: int = 2) -> ModelBatch:
    obs = Observation.fake(cfg, batch_size=b, slots=("top",))
    h = cfg.action_horizon
    return ModelBatch(
        obs, torch.randn(b, h, 32), torch.ones(b, 32, dtype=torch.bool), torch.zeros(b, h, dtype=torch.bool)
    )


def test_paper_ranks_and_trainable_counts() -> None:
    cfg = get_model_config("pi05_tiny")
    model = Pi05Model(cfg)
    base_total = sum(p.numel() for p in model.parameters())
    counts = trainable_counts(apply_lora(model, LoraSettings(train_vision=False, train_projections=False)))
    assert counts["lora_vlm"] == _expected_lora(cfg.vlm, 16)
    assert counts["lora_expert"] == _expected_lora(cfg.expert, 32)
    assert counts["full_trained"] == 0 and counts["frozen"] == base_total

    with_vision = trainable_counts(apply_lora(Pi05Model(cfg), LoraSettings()))
    vision = sum(p.numel() for p in Pi05Model(cfg).vision.parameters())
    heads = sum(
        p.numel()
        for n, p in Pi05Model(cfg).named_parameters()
        if n.startswith(("vision_proj", "action_in_proj", "action_out_proj", "time_mlp"))
    )
    assert with_vision["full_trained"] == vision + heads
    assert with_vision["frozen_trained"] == 0


def test_frozen_weights_bit_identical_after_a_step() -> None:
    torch.manual_seed(0)
    model = randomize_(Pi05Model(get_model_config("pi05_dummy")))
    frozen_before = {n: p.detach().clone() for n, p in model.named_parameters() if n.startswith(("vlm", "expert"))}
    peft_model = apply_lora(model, LoraSettings())
    trainable = [p for p in peft_model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(trainable, lr=1e-2, weight_decay=0.1)
    for _ in range(2):
        opt.zero_grad()
        peft_model.compute_loss(_batch(model.config)).mean().backward()
        opt.step()
    lora_b = [p for n, p in peft_model.named_parameters() if "lora_B" in n]
    assert any(p.abs().sum() > 0 for p in lora_b)  # the adapters did move
    checked = 0
    for n, p in model.named_parameters():
        key = n.replace(".base_layer", "")
        if key in frozen_before:
            assert torch.equal(p, frozen_before[key]), n
            checked += 1
    assert checked == len(frozen_before)


def test_merged_equals_unmerged_and_adapters_round_trip(tmp_path: Path) -> None:
    torch.manual_seed(1)
    cfg = get_model_config("pi05_dummy")
    base_state = randomize_(Pi05Model(cfg), seed=2).state_dict()
    model = Pi05Model(cfg)
    model.load_state_dict(base_state)
    settings = LoraSettings()
    peft_model = apply_lora(model, settings)
    with torch.no_grad():  # adapters as after training: B != 0
        for n, p in peft_model.named_parameters():
            if "lora_" in n or "modules_to_save" in n:
                p.add_(torch.randn_like(p) * 0.05)
    peft_model.eval()
    batch = _batch(cfg)
    noise = torch.randn_like(batch.actions)
    unmerged = peft_model.sample_actions(batch.obs, noise=noise)
    save_adapter(peft_model, tmp_path / "adapter", settings)
    files = {p.name for p in (tmp_path / "adapter").iterdir()}
    assert {"adapter_model.safetensors", "adapter_config.json", "chorus_lora.json"} <= files
    assert json.loads((tmp_path / "adapter" / "adapter_config.json").read_text())["r"] == 16

    fresh = Pi05Model(cfg)
    fresh.load_state_dict(base_state)
    reloaded = load_adapter(fresh, tmp_path / "adapter").eval()
    torch.testing.assert_close(reloaded.sample_actions(batch.obs, noise=noise), unmerged)

    merged = merge(peft_model).eval()
    assert isinstance(merged, Pi05Model) and not any("lora_" in n for n, _ in merged.named_parameters())
    torch.testing.assert_close(merged.sample_actions(batch.obs, noise=noise), unmerged, rtol=1e-4, atol=1e-5)
    assert not torch.allclose(unmerged, Pi05Model(cfg).eval().sample_actions(batch.obs, noise=noise))
