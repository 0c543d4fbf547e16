"""`chorus model configs | inspect | random`, and one-line errors for checkpoints that do not fit."""

from __future__ import annotations

from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from chorus.cli import main


def run(capsys, *args) -> tuple[int, str, str]:
    code = main([str(a) for a in args])
    out = capsys.readouterr()
    return code, out.out, out.err


def test_configs_lists_sizes(capsys) -> None:
    code, out, _ = run(capsys, "model", "configs")
    assert code == 0
    assert "pi05_tiny" in out and "3.35B" in out  # π0.5: 3.35 B parameters, counted on the meta device


def test_random_then_inspect_each_layout(capsys, tmp_path: Path) -> None:
    for layout in ("openpi", "lerobot"):
        d = tmp_path / layout
        code, _, err = run(capsys, "model", "random", d, "--config", "pi05_dummy", "--layout", layout)
        assert code == 0, err
        code, out, _ = run(capsys, "model", "inspect", d)
        assert code == 0
        assert f"layout: {layout}" in out and "ok: every tensor fits" in out
        assert "552,416" in out  # total parameters of pi05_dummy
    code, _, err = run(capsys, "model", "random", tmp_path / "openpi")
    assert code == 2 and "not empty" in err


def test_inspect_reports_missing_and_bad_shapes(capsys, tmp_path: Path) -> None:
    d = tmp_path / "ck"
    assert run(capsys, "model", "random", d, "--config", "pi05_dummy", "--layout", "openpi")[0] == 0
    tensors = load_file(str(d / "model.safetensors"))
    del tensors["action_out_proj.weight"]
    save_file(tensors, str(d / "model.safetensors"))
    code, out, _ = run(capsys, "model", "inspect", d)
    assert code == 0 and "missing 1: action_out_proj.weight" in out and "does not fully fit" in out
    tensors["action_out_proj.weight"] = torch.zeros(7, 7)
    save_file(tensors, str(d / "model.safetensors"))
    code, _, err = run(capsys, "model", "inspect", d)
    assert code == 2
    assert err.count("\n") == 1 and "'action_out_proj.weight' has shape [7, 7]" in err
    code, _, err = run(capsys, "model", "inspect", tmp_path / "nowhere")
    assert code == 2 and "no such checkpoint directory" in err


def test_repatch_keeps_what_the_model_learned(capsys, tmp_path: Path) -> None:
    from chorus.models.pi05.model import Observation
    from chorus.models.weights import load_pretrained

    src = tmp_path / "p8"
    assert run(capsys, "model", "random", src, "--config", "pi05_dummy", "--seed", "3")[0] == 0
    code, out, err = run(capsys, "model", "repatch", src, tmp_path / "p16", "--patch-size", "16")
    assert code == 0, err
    assert "16 -> 4 tokens" in out
    old, _ = load_pretrained(src)
    new, report = load_pretrained(tmp_path / "p16")
    assert report.ok and new.config.vision.patch_size == 16 and new.config.vision.num_tokens == 4
    # A 16-px patch embeds as the mean of its four 8-px sub-patches' embeddings (no position term) ...
    img = torch.rand(2, 3, 32, 32) * 2 - 1
    with torch.no_grad():
        fine = old.vision.embeddings.patch_embedding(img)  # (2, W, 4, 4)
        coarse = new.vision.embeddings.patch_embedding(img)  # (2, W, 2, 2)
    torch.testing.assert_close(coarse, torch.nn.functional.avg_pool2d(fine, 2), atol=1e-5, rtol=1e-5)
    # ... its position embedding is the mean of theirs; all other weights are unchanged.
    pos8 = old.vision.embeddings.position_embedding.weight.detach().view(4, 4, -1)
    pos16 = new.vision.embeddings.position_embedding.weight.detach().view(2, 2, -1)
    torch.testing.assert_close(pos16[0, 1], pos8[0:2, 2:4].mean(dim=(0, 1)))
    torch.testing.assert_close(pos16[1, 0], pos8[2:4, 0:2].mean(dim=(0, 1)))
    o, n = old.state_dict(), new.state_dict()
    for k in o:
        if "vision.embeddings" not in k:
            assert torch.equal(o[k], n[k]), k
    actions = new.sample_actions(Observation.fake(new.config, batch_size=2, slots=("top", "wrist")))
    assert actions.shape == (2, new.config.action_horizon, 32) and torch.isfinite(actions).all()
    code, _, err = run(capsys, "model", "repatch", src, tmp_path / "p12", "--patch-size", "12")
    assert code == 2 and "not a multiple" in err
