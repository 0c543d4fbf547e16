"""Check CHORUS's π0.5 against LeRobot's PyTorch port, number for number, on random weights.

LeRobot's ``PI05Pytorch`` (which follows openpi's ``PI0Pytorch``) builds a model; its weights, all
randomised (the zero-initialised adaRMS layers too), are saved the way LeRobot saves a policy
(``safetensors.torch.save_model``, keys under ``model.``) next to a LeRobot ``config.json``. CHORUS then
loads that directory with ``chorus.models.weights.load_pretrained`` and both models get the same
images, prompt tokens, noise and flow times. Compared: the prefix embedding, the per-element
flow-matching loss of a training pass and the actions of a 10-step sampling run.

LeRobot's pi05 needs its own environment (it is not a CHORUS dependency): Python 3.11, lerobot 0.4.4,
transformers 4.53.2 with openpi's ``transformers_replace`` files copied over it (as LeRobot's docs say).
LeRobot's port only knows the full Gemma widths, so its Gemma config function is swapped for openpi's
``dummy`` widths to keep the check small (the vision tower stays SigLIP So400m/14, here at 56 px):

    PYTHONPATH=src /path/to/lerobot-venv/bin/python scripts/check_pi05_parity.py

Exits 0 and prints "parity ok" when every difference is below 1e-4.
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

import torch
from lerobot.policies.pi05 import modeling_pi05 as lr
from lerobot.policies.pi05.configuration_pi05 import PI05Config
from safetensors.torch import save_model
from torch import nn

from chorus.models.pi05.model import Observation
from chorus.models.weights import load_pretrained

TOL = 1e-4
B, H, IMG, L = 2, 8, 56, 24


def dummy_gemma(_variant: str):  # openpi's `dummy` widths
    return lr.GemmaConfig(width=64, depth=4, mlp_dim=128, num_heads=8, num_kv_heads=1, head_dim=16)


class Wrapper(nn.Module):
    """A policy's state dict holds the network under ``model.``, as LeRobot's PI05Policy does."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model


def main() -> int:
    torch.manual_seed(0)
    lr.get_gemma_config = dummy_gemma
    # Variant names LeRobot's config accepts; the swapped Gemma config function makes both `dummy`.
    cfg = PI05Config(
        paligemma_variant="gemma_2b",
        action_expert_variant="gemma_300m",
        dtype="float32",
        chunk_size=H,
        n_action_steps=H,
    )
    cfg.image_resolution = (IMG, IMG)
    ref = lr.PI05Pytorch(cfg).eval()
    # LeRobot sizes PaliGemma's projector to 2048 (gemma_2b's width) whatever the variant: resize it.
    ref.paligemma_with_expert.paligemma.model.multi_modal_projector.linear = nn.Linear(1152, 64)
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for p in ref.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * 0.05)

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        save_model(Wrapper(ref), str(out / "model.safetensors"))
        meta = {
            "type": "pi05",
            "paligemma_variant": "dummy",
            "action_expert_variant": "dummy",
            "chunk_size": H,
            "max_action_dim": 32,
            "tokenizer_max_length": L,
            "image_resolution": [IMG, IMG],
        }
        (out / "config.json").write_text(json.dumps(meta))
        ours, report = load_pretrained(out)
    ours.eval()
    print(
        f"loaded: layout={report.layout} missing={len(report.missing)} unexpected={len(report.unexpected)} "
        f"ignored={report.ignored} notes={report.notes}"
    )

    images = [torch.rand(B, 3, IMG, IMG, generator=g) * 2 - 1 for _ in range(2)]
    img_masks = [torch.ones(B, dtype=torch.bool), torch.tensor([True, False])]
    tokens = torch.randint(0, 257_152, (B, L), generator=g)
    masks = torch.arange(L)[None] < torch.tensor([[L], [L - 7]])
    obs = Observation({"a": images[0], "b": images[1]}, {"a": img_masks[0], "b": img_masks[1]}, tokens, masks)
    actions = torch.randn(B, H, 32, generator=g)
    noise = torch.randn(B, H, 32, generator=g)
    tau = torch.tensor([0.3, 0.85])

    diffs = {}
    with torch.no_grad():
        ref_prefix, ref_pad, _ = ref.embed_prefix(images, img_masks, tokens, masks)
        our_prefix, our_pad, _ = ours.embed_prefix(obs)
        assert torch.equal(ref_pad, our_pad)
        diffs["prefix embedding"] = (ref_prefix - our_prefix)[our_pad].abs().max().item()

        ref_loss = ref.forward(images, img_masks, tokens, masks, actions, noise=noise, time=tau)  # (B, H, 32)
        t = tau[:, None, None]
        v = ours.predict_velocity(obs, t * noise + (1 - t) * actions, tau)
        diffs["training loss per element"] = (ref_loss - (v - (noise - actions)).square()).abs().max().item()

        ref_actions = ref.sample_actions(images, img_masks, tokens, masks, noise=noise, num_steps=10)
        our_actions = ours.sample_actions(obs, noise=noise, num_steps=10)
        diffs["sampled actions (10 steps)"] = (ref_actions - our_actions).abs().max().item()
        diffs["(scale of the actions)"] = ref_actions.abs().mean().item()

    for k, d in diffs.items():
        print(f"{k:32s} max |diff| = {d:.3e}")
    bad = [k for k, d in diffs.items() if not k.startswith("(") and d > TOL]
    if bad:
        print(f"parity FAILED: {bad}")
        return 1
    print("parity ok")
    return 0


if __name__ == "__main__":
    sys.exit(main())
