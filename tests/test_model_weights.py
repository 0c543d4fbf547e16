"""Checkpoint layouts: small random checkpoints in openpi's, LeRobot's and our layout load tensor for tensor."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

from chorus.errors import ChorusError
from chorus.models import Pi05Model, get_model_config
from chorus.models.weights import (
    LM_HEAD,
    from_layout,
    load_pretrained,
    save_pretrained,
    to_layout,
)

from .conftest import randomize_

LAYOUTS = ("chorus", "openpi", "lerobot")


def _openpi_names(model: Pi05Model) -> set[str]:
    return {to_layout(k, "openpi") for k in model.state_dict()}


def test_names_are_openpis() -> None:
    names = _openpi_names(Pi05Model(get_model_config("pi05_dummy")))
    for expected in (
        "paligemma_with_expert.paligemma.model.vision_tower.vision_model.embeddings.patch_embedding.weight",
        "paligemma_with_expert.paligemma.model.vision_tower.vision_model.encoder.layers.0.mlp.fc1.weight",
        "paligemma_with_expert.paligemma.model.vision_tower.vision_model.post_layernorm.bias",
        "paligemma_with_expert.paligemma.model.multi_modal_projector.linear.weight",
        "paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight",
        "paligemma_with_expert.paligemma.model.language_model.layers.3.self_attn.q_proj.weight",
        "paligemma_with_expert.paligemma.model.language_model.layers.0.input_layernorm.weight",
        "paligemma_with_expert.paligemma.model.language_model.norm.weight",
        "paligemma_with_expert.gemma_expert.model.layers.0.input_layernorm.dense.weight",
        "paligemma_with_expert.gemma_expert.model.layers.2.post_attention_layernorm.dense.bias",
        "paligemma_with_expert.gemma_expert.model.norm.dense.weight",
        "action_in_proj.weight",
        "action_out_proj.bias",
        "time_mlp_in.weight",
        "time_mlp_out.bias",
    ):
        assert expected in names, expected
    assert not any("gemma_expert.model.embed_tokens" in n for n in names)
    assert from_layout("model.action_in_proj.weight", "lerobot") == "action_in_proj.weight"
    assert from_layout("paligemma_with_expert.gemma_expert.lm_head.weight", "openpi") is None


@pytest.mark.parametrize("layout", LAYOUTS)
def test_every_tensor_lands_where_it_belongs(tmp_path: Path, layout: str) -> None:
    src = randomize_(Pi05Model(get_model_config("pi05_dummy")), seed=3)
    save_pretrained(src, tmp_path, layout=layout)
    on_disk = load_file(str(tmp_path / "model.safetensors"))
    if layout == "lerobot":
        assert all(k.startswith("model.") for k in on_disk)
    model, report = load_pretrained(tmp_path)
    assert report.layout == layout and report.ok
    assert model.config == src.config
    for name, tensor in model.state_dict().items():
        torch.testing.assert_close(tensor, on_disk[to_layout(name, layout)], rtol=0, atol=0, msg=name)


@pytest.mark.parametrize("layout", ["openpi", "lerobot"])
def test_real_config_json_without_our_header(tmp_path: Path, layout: str) -> None:
    """A checkpoint converted by openpi/LeRobot: variant names in config.json, no CHORUS metadata, the
    token embedding stored only under the tied lm_head name, and the expert's unused lm_head present."""
    src = randomize_(Pi05Model(get_model_config("pi05_dummy")), seed=4)
    save_pretrained(src, tmp_path, layout=layout, tie_lm_head=True)
    tensors = load_file(str(tmp_path / "model.safetensors"))
    outer = "model." if layout == "lerobot" else ""
    tensors[outer + "paligemma_with_expert.gemma_expert.lm_head.weight"] = torch.zeros(3, 64)
    save_file(tensors, str(tmp_path / "model.safetensors"), metadata={"format": "pt"})
    meta = json.loads((tmp_path / "config.json").read_text())
    assert meta["paligemma_variant"] == "dummy"
    model, report = load_pretrained(tmp_path)
    assert report.ok and len(report.ignored) == 1 and "lm_head" in report.notes[0]
    torch.testing.assert_close(model.vlm.embed_tokens.weight, tensors[outer + LM_HEAD])
    c = model.config
    assert (c.vlm, c.expert, c.action_horizon) == (src.config.vlm, src.config.expert, src.config.action_horizon)
    assert c.vision.image_size == 32 and c.vision.depth == 1  # read from shapes


def test_shapes_only_when_no_config_json(tmp_path: Path) -> None:
    src = randomize_(Pi05Model(get_model_config("pi05_tiny")), seed=5)
    save_pretrained(src, tmp_path, layout="openpi")
    (tmp_path / "config.json").unlink()
    tensors = load_file(str(tmp_path / "model.safetensors"))
    save_file(tensors, str(tmp_path / "model.safetensors"))  # drop our header too
    model, _ = load_pretrained(tmp_path)
    c, s = model.config, src.config
    assert (c.vlm, c.expert, c.vision.image_size, c.vision.patch_size, c.vocab_size) == (
        s.vlm,
        s.expert,
        s.vision.image_size,
        s.vision.patch_size,
        s.vocab_size,
    )


def test_missing_unexpected_and_mismatched_keys(tmp_path: Path) -> None:
    save_pretrained(Pi05Model(get_model_config("pi05_dummy")), tmp_path, layout="openpi")
    path = tmp_path / "model.safetensors"
    good = load_file(str(path))

    def write(tensors: dict[str, torch.Tensor]) -> None:
        save_file(tensors, str(path), metadata={"format": "pt"})

    bad = dict(good)
    q = "paligemma_with_expert.paligemma.model.language_model.layers.1.self_attn.q_proj.weight"
    bad[q] = torch.zeros(5, 5)
    write(bad)
    with pytest.raises(ChorusError, match=r"layers\.1\.self_attn\.q_proj\.weight' has shape \[5, 5\]"):
        load_pretrained(tmp_path)

    missing = dict(good)
    del missing["time_mlp_out.bias"]
    missing["paligemma_with_expert.extra_thing.weight"] = torch.zeros(1)
    write(missing)
    with pytest.raises(ChorusError, match=r"missing 1 \(first: time_mlp_out\.bias\); unexpected 1"):
        load_pretrained(tmp_path)
    model, report = load_pretrained(tmp_path, strict=False)
    assert report.missing == ["time_mlp_out.bias"] and report.unexpected == ["paligemma_with_expert.extra_thing.weight"]
    assert torch.isfinite(model.time_mlp_out.bias).all()

    pi0 = dict(good)
    pi0["state_proj.weight"] = torch.zeros(64, 32)
    write(pi0)
    with pytest.raises(ChorusError, match="belongs to π0"):
        load_pretrained(tmp_path)


def test_unloadable_directories(tmp_path: Path) -> None:
    with pytest.raises(ChorusError, match="no such checkpoint"):
        load_pretrained(tmp_path / "nope")
    (tmp_path / "pytorch_model.bin").write_bytes(b"\x80\x04")
    with pytest.raises(ChorusError, match="pickles, which CHORUS never loads"):
        load_pretrained(tmp_path)
    (tmp_path / "model.safetensors").write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{broken")
    with pytest.raises(ChorusError, match="cannot read safetensors"):
        load_pretrained(tmp_path)
    save_file({"foo.weight": torch.zeros(1)}, str(tmp_path / "model.safetensors"))
    with pytest.raises(ChorusError, match=r"no π0\.5 parameters"):
        load_pretrained(tmp_path)


def test_outputs_survive_a_layout_round_trip(tmp_path: Path) -> None:
    from chorus.models import Observation

    src = randomize_(Pi05Model(get_model_config("pi05_dummy")), seed=6).eval()
    obs = Observation.fake(src.config, batch_size=2, slots=("top",))
    noise = torch.randn(2, src.config.action_horizon, 32)
    save_pretrained(src, tmp_path / "a", layout="lerobot")
    model, _ = load_pretrained(tmp_path / "a")
    torch.testing.assert_close(model.eval().sample_actions(obs, noise=noise), src.sample_actions(obs, noise=noise))
